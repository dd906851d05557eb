#!/usr/bin/env bash
# Build gen_visp_reference.cpp against the system ViSP (Debian bookworm:
# `apt-get install -y libvisp-dev`, ViSP 3.5.0, pkg-config name `visp`) and
# regenerate servo/tests/data/visp_vpservo.json.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
out="$repo/servo/tests/data/visp_vpservo.json"
if [ -n "${BUILD_DIR:-}" ]; then
  build="$BUILD_DIR"
else
  build="$(mktemp -d)"
  trap 'rm -rf "$build"' EXIT
fi

pkg-config --exists visp || { echo "pkg-config cannot find 'visp' (install libvisp-dev)" >&2; exit 1; }
echo "ViSP $(pkg-config --modversion visp)" >&2

g++ -O2 -o "$build/gen_visp_reference" "$here/gen_visp_reference.cpp" $(pkg-config --cflags --libs visp)

mkdir -p "$(dirname "$out")"
# Single-threaded: the timing is for one core, and the machine may be shared.
OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 "$build/gen_visp_reference" "$out"

python3 -m json.tool "$out" > /dev/null && echo "valid JSON: $out" >&2
