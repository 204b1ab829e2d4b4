#!/usr/bin/env bash
# Run on your own machine after ../shared/device/prepare.sh (which writes .device-carry/p1..p3, the Warp wheel in
# three 50 MB parts). Repacks Warp for the GPU machine in two calls instead of three: the wheel's files without
# warp/tests and warp/examples, as one xz tarball (98 MB for Warp 1.19.0; about 4 minutes of xz on 2 cores), split
# into .device-carry/q1 and .device-carry/q2 (each under the 64 MiB a call may carry). Then, on the device tool:
#   1. `mkdir -p /tmp/parts && cp .device-carry/q1/* /tmp/parts/`, carry [".device-carry/q1"]
#   2. `bash .device-carry/q2/install-warp-xz.sh && ...`, carry [".device-carry/q2"]  (unpacks into /tmp/site)
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root/.device-carry"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cat p1/part0 p2/part1 p3/part2 > "$work/warp.whl"
python3 -m zipfile -e "$work/warp.whl" "$work/site"
rm -rf "$work/site/warp/tests" "$work/site/warp/examples"
tar cf - -C "$work/site" . | xz -T0 -9e > "$work/warp_site.tar.xz"
size=$(stat -c %s "$work/warp_site.tar.xz")
half=$(( (size + 1) / 2 ))
[ "$half" -lt 60000000 ] || { echo "tarball of $size bytes needs more than two parts" >&2; exit 1; }
rm -rf q1 q2 && mkdir -p q1 q2
split -b "$half" -d -a 1 "$work/warp_site.tar.xz" "$work/xpart"
mv "$work/xpart0" q1/ && mv "$work/xpart1" q2/
sum=$(md5sum "$work/warp_site.tar.xz" | cut -d' ' -f1)
cat > q2/install-warp-xz.sh <<EOS
#!/usr/bin/env bash
# On the GPU machine, after q1 is in /tmp/parts: unpack Warp (xz tarball of the wheel's files) into /tmp/site.
set -euo pipefail
here=\$(cd "\$(dirname "\$0")" && pwd)
cat /tmp/parts/xpart0 "\$here/xpart1" > /tmp/warp_site.tar.xz
echo "$sum  /tmp/warp_site.tar.xz" | md5sum -c -
mkdir -p /tmp/site && xz -dc -T0 /tmp/warp_site.tar.xz | tar xf - -C /tmp/site
PYTHONPATH=/tmp/site python3 -c "import warp as wp; wp.init(); print('warp', wp.config.version, wp.get_cuda_devices())"
EOS
du -sh q1 q2
