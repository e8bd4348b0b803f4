#!/usr/bin/env bash
# Build the package parts that tools/device/gpu_install.sh unpacks on a bare GPU machine (no registry
# there; each device call carries at most 64 MiB). Run here, where PyPI is reachable:
#   bash tools/device/gpu_pack.sh            # -> .gpu3/site.part.00, .01 and .gpu3/deps/ (git-ignored)
# The wheels (cp312, manylinux) are unpacked and pruned before compression: tests, examples,
# Ray's Java jars, dashboard client and libraries (rllib, tune, train, serve, llm), Warp's CPU
# compiler warp-clang (CUDA builds go through NVRTC in warp.so; a GPU generation ran to the end
# without it, H100, 2026-12-13) and zstandard's cffi backend.
# Then one tar.xz, split in PARTS (2) pieces so each piece plus the tree fits one carry.
# RAY=0 DEST=.gpu4 leaves Ray out (generation benchmarks need no Ray): 2 parts of 43.8 MB (built here 2026-12-18).
set -euo pipefail
cd "$(dirname "$0")/../.."
DEST=${DEST:-.gpu3}; PARTS=${PARTS:-2}; WHEELS=${WHEELS:-/tmp/gpu-wheels}; RAY=${RAY:-1}
grep -qx "/$DEST/" .git/info/exclude 2>/dev/null || echo "/$DEST/" >> .git/info/exclude
mkdir -p "$WHEELS" "$DEST/deps"
get() { python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 --dest "$1" "${@:2}"; }
get "$WHEELS" warp-lang==1.19.0 newton==1.8.0 ray==2.61.0 mcap zstandard jsonschema \
  jsonschema-specifications referencing rpds-py
# small Ray dependencies; gpu_install.sh installs only those the image lacks
get "$DEST/deps" msgpack protobuf click filelock pyyaml requests urllib3 idna charset-normalizer \
  certifi packaging
site=$(mktemp -d)
for w in "$WHEELS"/*.whl; do
  [[ $RAY == 0 && $(basename "$w") == ray-* ]] && continue
  python3 -m zipfile -e "$w" "$site"
done
( cd "$site"
  rm -rf warp/bin/warp-clang.so zstandard/_cffi.*.so ray/jars ray/dashboard/client \
    ray/rllib ray/tune ray/train ray/serve ray/llm warp/examples newton/examples
  find . -depth -type d \( -name tests -o -name __pycache__ \) -exec rm -rf {} + )
rm -f "$DEST"/site.part.*
tar c -C "$site" . | xz -T0 -6 > "$site.tar.xz"
split -n "$PARTS" -d "$site.tar.xz" "$DEST/site.part."
rm -rf "$site" "$site.tar.xz"
ls -l "$DEST"/site.part.*
