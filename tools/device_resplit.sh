#!/usr/bin/env bash
# Re-split the wheel bundle of ../shared/device/prepare-wheels (.device/p1 .. pK, 60 MB parts)
# into parts of 46 MB (.device/q1 .. qM), so that one part and the tracked tree (about 9 MB)
# stay under the 64 MiB a device call carries. The last part gets the install script and the
# manifest. Make the calls back to back:
#   call k < M:  mkdir -p /tmp/wheelparts && cp .device/qk/part* /tmp/wheelparts/      carry [".device/qk"]
#   call M:      .device/qM/install && export PYTHONPATH=/tmp/site && python3 -m pip install -q \
#                --no-deps --no-build-isolation --no-index -e . && OUT=$OUT bash benchmarks/gpu_session.sh first
set -euo pipefail
cd "$(dirname "$0")/.."
last=$(ls -d .device/p* | sort -V | tail -1)
tmp=$(mktemp -d)
cat $(ls .device/p*/part* | awk -F part '{print $NF" "$0}' | sort -n | cut -d" " -f2) > "$tmp/all"
split -b 46000000 -d -a 1 "$tmp/all" "$tmp/part"
rm -rf .device/q*
k=0
for f in $(ls "$tmp"/part* | sort -V); do
  k=$((k + 1)); mkdir -p ".device/q$k"; mv "$f" ".device/q$k/part$((k - 1))"
done
cp "$last/install" "$last/manifest" ".device/q$k/"
rm -rf "$tmp"
du -sh .device/q*
