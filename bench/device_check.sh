#!/usr/bin/env bash
# On the GPU machine (see ../shared/device/README.md), after Warp and Taichi are in /tmp/site:
#   bash bench/device_check.sh
# installs unilion into /tmp/proj, runs the CUDA tests and the GPU benchmarks; logs and JSON go to $OUT.
# STEPS (space-separated: tests ops scan scan_check mixer subm lift profile breakdown stamps launch host backbone
# backbone_ckpt backbone_ref) picks a subset (breakdown: bench/backward_breakdown.py, BREAKDOWN_ARGS e.g. --ops scan;
# stamps: bench/host_stamps.py, STAMPS_ARGS e.g. --ops lift)
# (backbone: block checkpointing as each config sets it, paper_lct on, BACKBONE_ARGS=--no-checkpoint for none;
# backbone_ckpt: batch 2 with block checkpointing, for the 40 GB target; BACKBONE_CONFIGS / BACKBONE_BATCHES /
# BACKBONE_TAG / BACKBONE_REF_REPEAT / BACKBONE_REF_WARMUP narrow the backbone steps and name their files;
# BACKBONE_REF_ROWS=--no-total times the reference per module instead of whole); SCAN_BACKENDS the scan's backends
# (warp taichi reference); SCAN_PLANS the Warp schedules the scan step also times (CHUNKxSUB[f] or seq);
# SCAN_LAYOUTS (contiguous time-major) the layouts of u, delta, z it times; SCAN_ARGS more bench arguments
# (e.g. --kernel-times); TESTS_PATHS / TESTS_K the test files and -k expression of the tests step (tests, cuda; "cuda and
# not taichi" where Taichi is not installed);
# SCAN_DEVICE / SCAN_SHAPE a local dry run of the scan step (e.g. cpu, "2 64 256 16").
# scan_check: bench/scan_check.py (the default Warp scan against the reference), SCAN_CHECK_ARGS more arguments
# (e.g. --plans 64x2 64x2f 64x2fs 64x2fsw 64x2fswp: which schedule option a failure is in).
set -uo pipefail
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
rm -rf /tmp/proj && python3 -m pip install -q --no-deps --no-build-isolation --no-index --target /tmp/proj . || exit 1  # fresh: --target keeps an older copy
export PYTHONPATH=/tmp/proj:$PYTHONPATH
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
steps=${STEPS:-tests ops scan mixer subm lift}
step() {  # step NAME TIMEOUT_S COMMAND...: run with a time limit, log to $OUT/NAME.log
  local name=$1 limit=$2
  shift 2
  echo "=== $name"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "rc=$?" >> "$OUT/$name.log"
  tail -n 30 "$OUT/$name.log"
}
scan_backends=${SCAN_BACKENDS:-warp taichi reference}
for name in $steps; do  # in the order given
  case $name in
    tests)
      k=${TESTS_K:-cuda}
      if ! python3 -c "import taichi" > /dev/null 2>&1 && [ -z "${TESTS_K:-}" ]; then
        k="cuda and not taichi"; echo "taichi is not installed here (p4): its tests are deselected"
      fi
      step tests "${TESTS_TIMEOUT:-400}" python3 -m pytest -q -p no:cacheprovider ${TESTS_PATHS:-tests} -k "$k" \
        ${TESTS_ARGS:-} ;;
    scan) step scan "${SCAN_TIMEOUT:-400}" bash -c "for layout in ${SCAN_LAYOUTS:-contiguous time-major}; do
      python3 bench/bench_selective_scan.py --device ${SCAN_DEVICE:-cuda} --shape ${SCAN_SHAPE:-37 256 4096 16} --layout \$layout \
      --backends $scan_backends --warp-plans ${SCAN_PLANS:-} --repeat 7 --warmup 2 ${SCAN_ARGS:-} &&
      python3 bench/bench_selective_scan.py --device ${SCAN_DEVICE:-cuda} --shape ${SCAN_SHAPE:-37 256 4096 16} --dtype bfloat16 --layout \$layout \
      --backends $scan_backends --repeat 7 --warmup 2; done" ;;
    scan_check) step scan_check 200 python3 bench/scan_check.py --device ${SCAN_DEVICE:-cuda} ${SCAN_CHECK_ARGS:-} ;;
    ops) step ops 100 python3 bench/gpu.py --out "$OUT/ops.json" ;;
    mixer) step mixer 150 python3 bench/bench_mamba_mixer.py --device cuda ${MIXER_ARGS:-} ;;
    subm) step subm 240 bash -c "for d in float32 float16; do python3 bench/bench_subm_conv.py --device cuda \
      --no-idle-wait --keep 0.35 --dtype \$d ${SUBM_ARGS:-}; done" ;;
    lift) step lift 120 python3 bench/bench_camera_lift.py --device cuda ${LIFT_ARGS:-} ;;
    profile) step profile 300 python3 bench/profile_cuda.py ${PROFILE_ARGS:-} ;;
    breakdown) step breakdown 200 python3 bench/backward_breakdown.py --device cuda ${BREAKDOWN_ARGS:-} ;;
    stamps) step stamps 200 python3 bench/host_stamps.py --device cuda ${STAMPS_ARGS:-} ;;
    launch) step launch 60 python3 bench/launch_overhead.py --device cuda ;;
    host) step host 120 python3 bench/host_ab.py --device cuda ;;
    backbone) step backbone "${BACKBONE_TIMEOUT:-500}" python3 bench/bench_backbone.py --device cuda \
      --config ${BACKBONE_CONFIGS:-paper_lc paper_lct} --batch ${BACKBONE_BATCHES:-1 2} --backend warp ${BACKBONE_ARGS:-} \
      --json "$OUT/backbone_warp${BACKBONE_TAG:-}.json" --markdown "$OUT/backbone_warp${BACKBONE_TAG:-}.md" ;;
    backbone_ckpt) step backbone_ckpt "${BACKBONE_TIMEOUT:-500}" python3 bench/bench_backbone.py --device cuda \
      --config ${BACKBONE_CONFIGS:-paper_lc paper_lct} --batch 2 --backend warp --checkpoint --no-modules --repeat 3 \
      --json "$OUT/backbone_ckpt.json" --markdown "$OUT/backbone_ckpt.md" ;;
    backbone_ref) step backbone_ref "${BACKBONE_TIMEOUT:-500}" python3 bench/bench_backbone.py --device cuda \
      --config ${BACKBONE_CONFIGS:-paper_lc paper_lct} --batch ${BACKBONE_BATCHES:-1 2} --backend reference ${BACKBONE_REF_ROWS:---no-modules} \
      --repeat ${BACKBONE_REF_REPEAT:-2} --warmup ${BACKBONE_REF_WARMUP:-1} ${BACKBONE_ARGS:-} --json "$OUT/backbone_ref${BACKBONE_TAG:-}.json" --markdown "$OUT/backbone_ref${BACKBONE_TAG:-}.md" ;;
    *) echo "unknown step $name" ;;
  esac
done
exit 0
