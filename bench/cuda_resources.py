"""Registers and stack frame (local memory) of the Warp selective-scan CUDA kernels, compiled ahead of time
for an sm_90 (H100/H200) card on a machine without a GPU (Warp's bundled NVRTC), read from the cubins'
``.nv.info`` attributes. A non-zero stack frame means per-thread arrays or spills in local memory.
``--loops`` also counts the SASS instructions of every loop body (a backward branch; needs ``cuobjdump``, e.g.
the one Triton bundles, or $CUOBJDUMP): the issue-bound chunk_backward's cost per step follows that count.

    python bench/cuda_resources.py --plans 32x2 16x4 32x2s
    python bench/cuda_resources.py --plans 64x2fswpe8m128 --loops
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import struct
import subprocess
import tempfile
from pathlib import Path

from bench_selective_scan import parse_plan

EIATTR_REGCOUNT, EIATTR_FRAME_SIZE = 0x2F, 0x11
KERNELS = ("forward", "chunk_ends", "carry_states", "chunk_carries", "chunk_backward", "chunk_backward_states",
           "backward")


def cubin_resources(path: Path) -> dict[str, int]:
    """{"registers", "stack_bytes"} of the (single) kernel in a cubin: its EIATTR_REGCOUNT and
    EIATTR_FRAME_SIZE entries (format 0x04: attribute, u16 size, then u32 symbol index and u32 value)."""
    data = path.read_bytes()
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    names = sections[shstrndx][4]
    found = {"registers": -1, "stack_bytes": 0}
    for sec in sections:
        name = data[names + sec[0]: data.index(b"\0", names + sec[0])].decode()
        if name != ".nv.info":
            continue
        off, end = sec[4], sec[4] + sec[5]
        while off < end:
            fmt, attr = data[off], data[off + 1]
            if fmt == 0x04:
                size = struct.unpack_from("<H", data, off + 2)[0]
                if size >= 8 and attr in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE):
                    value = struct.unpack_from("<I", data, off + 8)[0]
                    key = "registers" if attr == EIATTR_REGCOUNT else "stack_bytes"
                    found[key] = max(found[key], value)
                off += 4 + size
            else:
                off += 4
    return found


def cuobjdump() -> str:
    """Path of a cuobjdump: $CUOBJDUMP, one on PATH, or Triton's bundled copy."""
    found = os.environ.get("CUOBJDUMP") or shutil.which("cuobjdump")
    if found:
        return found
    try:
        import triton
    except ImportError as err:
        raise SystemExit("--loops needs cuobjdump: set $CUOBJDUMP or install triton") from err
    return str(Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump")


def loop_sizes(path: Path) -> list[tuple[int, int]]:
    """(start address, instructions) of each loop in a cubin's SASS: a branch to a lower address closes one
    (``BRA.DIV`` fall-back paths excluded)."""
    sass = subprocess.run([cuobjdump(), "-sass", str(path)], capture_output=True, text=True, check=True).stdout
    loops = []
    for addr, text in re.findall(r"/\*([0-9a-f]{4,})\*/\s+([^;]*);", sass):
        target = re.search(r"BRA(?:\.[A-Z]+)*\s+`?\(?0x([0-9a-f]+)", text)
        if target and "DIV" not in text and int(target.group(1), 16) < int(addr, 16):
            start = int(target.group(1), 16)
            loops.append((start, (int(addr, 16) - start) // 16 + 1))
    return loops


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plans", nargs="+", default=["32x2"], metavar="CHUNKxSUB[flags][eN]",
                        help="plans named as bench_selective_scan.parse_plan reads them (fast math always on)")
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--n", type=int, default=16, help="state size")
    parser.add_argument("--loops", action="store_true", help="also the SASS instructions of each loop body")
    args = parser.parse_args()
    import warp as wp

    from unilion.kernels.selective_scan import warp as warp_scan

    wp.init()
    print(f"{'plan':<14}{'kernel':<22}{'registers':>10}{'stack B':>9}")
    for plan in args.plans:
        p = parse_plan(plan)
        ks = warp_scan._kernels(args.n, "float32", True, True, True, p.chunk, p.sub, True, True, p.keep_starts,
                                p.by_state, p.shuffle, p.split, p.prefetch, p.partials, p.backward_registers,
                                p.piece, p.keep_every)
        with tempfile.TemporaryDirectory() as tmp:
            for name in KERNELS:
                paths = wp.compile_aot_module(getattr(ks, name).module, arch=args.arch, module_dir=f"{tmp}/{name}",
                                              use_ptx=False)
                found = cubin_resources(Path(paths[0]))
                loops = ""
                if args.loops:
                    loops = "  loops " + ", ".join(f"{start:#x}: {size}" for start, size in loop_sizes(Path(paths[0])))
                print(f"{plan:<14}{name:<22}{found['registers']:>10}{found['stack_bytes']:>9}{loops}", flush=True)


if __name__ == "__main__":
    main()
