#!/usr/bin/env bash
# Warp's CPU compiler (warp-clang.so) for the offline GPU machine, which ../shared/device/pack-gpu.sh
# leaves out of its trimmed Warp. Newton needs it there: it builds a model's mesh adjacency and
# BVH with Warp kernels on the `cpu` device, even for a CUDA model, so without it every `xpbd` run
# on the card fails ('NoneType' object has no attribute 'wp_compile_cpp').
# Run after pack-gpu.sh, from the project's root:   bash .ci/pack-gpu-cpu-compiler.sh [WARP_VERSION]
# It adds .gpu/a/warp-clang.so.xz (about 20 MB; .gpu/a stays under the 64 MiB a transfer holds) and
# a line to .gpu/a/stage.sh that stages it; .ci/gpu-bench.sh puts it into the staged Warp.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
[ -f .gpu/a/stage.sh ] || { echo "no .gpu/a/stage.sh: run 'bash ../shared/device/pack-gpu.sh' first" >&2; exit 2; }
# the version rule of pack-gpu.sh
ver=${1:-$(python3 -c "import importlib.metadata as m; print(m.version('warp-lang'))" 2>/dev/null || echo 1.19.0)}
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_34_x86_64 -d "$tmp" "warp-lang==$ver"
python3 -c "import sys, zipfile, glob; zipfile.ZipFile(glob.glob(sys.argv[1] + '/*.whl')[0]).extract('warp/bin/warp-clang.so', sys.argv[1])" "$tmp"
xz -6 -T0 -c "$tmp/warp/bin/warp-clang.so" > .gpu/a/warp-clang.so.xz
grep -qF warp-clang .gpu/a/stage.sh || echo 'cp .gpu/a/warp-clang.so.xz /tmp/gpu-stage/ && echo "Warp CPU compiler staged"' >> .gpu/a/stage.sh
du -sh .gpu/a
