#!/usr/bin/env bash
# warp-lang for the GPU machine in parts that fit the device's carry. Its wheel (148.8 MB) is over
# the 64 MiB a call may carry beside the working tree; what MJX-Warp needs on an NVIDIA GPU is its
# Python package and bin/warp.so. This script downloads the wheel, drops warp-clang.so (Warp's CPU
# compiler, loaded only where it exists), the package's tests and examples, packs the rest with
# `xz -9e` (~79 MB) and splits it into ./.warp_gpu/part0, part1, part2, sized to what a call may
# carry beside the working tree (64 MiB in all, a MiB kept spare): part0 beside .whl too, the
# others alone. Then, on ONE warm machine (it keeps /tmp between calls
# only while warm: each call within idle_release_s of the last), carry one part a call:
#   call 1 (carry .whl .warp_gpu/part0): the wheels line of gpu_wheels.sh; mkdir -p /tmp/wp; cp .warp_gpu/part0 /tmp/wp/
#   call 2 (carry .warp_gpu/part1):      cp .warp_gpu/part1 /tmp/wp/
#   call 3 (carry .warp_gpu/part2):      cat /tmp/wp/part0 /tmp/wp/part1 .warp_gpu/part2 | xz -dc | tar -x -C /tmp/site
# after which `import warp` works under PYTHONPATH=/tmp/site and --physics-impl warp runs.
# Usage, from the project root: bash tools/gpu_image/warp_parts.sh   (~5 min: xz -9e on 2 cores;
# XZ_LEVEL=-0 packs in ~30 s, into more parts)
set -euo pipefail
VERSION=${VERSION:-1.18.0}
grep -qx '/.warp_gpu/' .git/info/exclude 2>/dev/null || echo '/.warp_gpu/' >> .git/info/exclude
work=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 -d "$work" "warp-lang==$VERSION"
(cd "$work" && python3 -m zipfile -e warp_lang-*.whl unpacked)
rm -rf "$work"/unpacked/warp/bin/warp-clang.so "$work"/unpacked/warp/tests "$work"/unpacked/warp/examples
tar -C "$work/unpacked" -c . | xz ${XZ_LEVEL:--9e} -T0 > "$work/warp_gpu.tar.xz"
rm -rf .warp_gpu && mkdir -p .warp_gpu
# bytes that travel anyway: tracked and untracked-not-ignored files (the device's working tree)
tree=$(git ls-files -z -co --exclude-standard | du -cb --files0-from=- | tail -1 | cut -f1)
whl=$(du -cb .whl 2>/dev/null | tail -1 | cut -f1)
room=$((64 * 1048576 - 1048576 - tree))
first=$((room - ${whl:-0})) total=$(stat -c %s "$work/warp_gpu.tar.xz")
if [ "$first" -le 0 ] || [ $((first + 2 * room)) -lt "$total" ]; then
    echo "the tree ($tree B) and .whl (${whl:-0} B) leave too little room for 3 parts of $total B" >&2
    exit 1
fi
head -c "$first" "$work/warp_gpu.tar.xz" > .warp_gpu/part0
rest=$(( (total - first + 1) / 2 ))
tail -c +$((first + 1)) "$work/warp_gpu.tar.xz" | split -b "$rest" -d -a 1 --numeric-suffixes=1 - .warp_gpu/part
rm -rf "$work"
ls -la .warp_gpu
