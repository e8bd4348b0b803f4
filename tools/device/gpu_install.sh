#!/usr/bin/env bash
# Install the carried packages on a bare GPU machine (no registry there): warp-lang 1.19, newton
# 1.8, ray 2.61, mcap, zstandard, jsonschema (cp312, unpacked, tar.xz in parts gathered under
# /tmp/parts by earlier calls), plus the small Ray dependencies the image lacks (wheels in
# /tmp/parts/deps, else .gpu2/deps). The .gpu3 packing drops warp-clang (Warp's CPU compiler;
# CUDA kernels compile through NVRTC in warp.so) and Ray's libraries (rllib, tune, train, serve,
# llm): two parts, not three. A GPU generation (Ray actor, H100, 2026-12-13) ran to the end
# without warp-clang; only CPU-device kernels need it. .gpu2 still has it.
# Build the parts with tools/device/gpu_pack.sh. Source this:  . tools/device/gpu_install.sh
mkdir -p /tmp/site
if [[ -d /tmp/parts && ! -f /tmp/site/.done ]]; then  # no parts: already installed here
  # the unpacked site-packages of the wheels (tests, examples, Ray's Java jars and dashboard JS
  # removed), tar.xz, split in parts small enough for one call's carry each
  if command -v xz >/dev/null; then
    cat /tmp/parts/site.part.* | xz -d | tar x -C /tmp/site
  else
    cat /tmp/parts/site.part.* | python -c "import lzma,sys,tarfile; tarfile.open(fileobj=lzma.open(sys.stdin.buffer), mode='r|').extractall('/tmp/site')"
  fi
  extra=()
  declare -A mod=([msgpack]=msgpack [protobuf]=google.protobuf [click]=click [filelock]=filelock
    [pyyaml]=yaml [requests]=requests [urllib3]=urllib3 [idna]=idna
    [charset_normalizer]=charset_normalizer [certifi]=certifi [packaging]=packaging)
  deps=/tmp/parts/deps; [[ -d $deps ]] || deps=.gpu2/deps
  for w in "$deps"/*.whl; do
    n=$(basename "$w"); n=${n%%-*}
    python -c "import ${mod[$n]:-$n}" 2>/dev/null || extra+=("$w")
  done
  echo "extra deps: ${extra[*]:-none}"
  if (( ${#extra[@]} )); then
    python -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "${extra[@]}"
  fi
  touch /tmp/site/.done
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warpcache
export DLO_DATA_CACHE=/tmp/dlo-cache RAY_DISABLE_USAGE_STATS=1
# Ray is optional: the .gpu4 packing (tools/device/gpu_pack.sh with RAY=0) leaves it out for speed runs
python -c "import warp, newton, mcap, zstandard; print('warp', warp.__version__, 'newton', newton.__version__)"
python -c "import ray; print('ray', ray.__version__)" 2>/dev/null || echo "ray not installed"
