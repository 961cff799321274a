#!/usr/bin/env bash
# Installs ONNX Runtime for the engine's ONNX tests and prints the line that points `ort` at it.
#
#   eval "$(.ci/onnxruntime.sh)"        # exports ORT_DYLIB_PATH in the calling shell
#
# The engine uses `ort` with `load-dynamic` (its default build downloads the runtime from a CDN at
# build time, which offline machines cannot do), so the shared library comes from the PyPI wheel,
# installed into a venv outside the repository: $SCOUT_ORT_VENV, default
# ~/.cache/scout/onnxruntime-<version>. A second run reuses it.
# stdout carries only the `export` line; progress goes to stderr.
set -euo pipefail

version="${SCOUT_ORT_VERSION:-1.31.1}"
venv="${SCOUT_ORT_VENV:-${HOME}/.cache/scout/onnxruntime-${version}}"
python="${PYTHON:-python3}"

find_library() {
  "$venv/bin/python" - <<'EOF'
import pathlib, onnxruntime
found = sorted(pathlib.Path(onnxruntime.__file__).parent.glob("capi/libonnxruntime.so.*"))
print(found[0] if found else "")
EOF
}

library=""
installed_version() {
  "$venv/bin/python" -c "import onnxruntime; print(onnxruntime.__version__)" 2>/dev/null || true
}
if [ -x "$venv/bin/python" ] && [ "$(installed_version)" = "$version" ]; then
  library="$(find_library)"
fi
if [ -z "$library" ]; then
  echo "== installing onnxruntime==$version into $venv" >&2
  # A bare CI image may have no Python: install Debian's when we can (root with apt-get).
  if ! "$python" -c "import venv, ensurepip" 2>/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "== installing python3-venv" >&2
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3 python3-venv >&2
    python=python3
  fi
  # Debian's python3 needs python3-venv for `-m venv`; say so instead of failing obscurely.
  if ! "$python" -m venv "$venv" >&2; then
    echo "error: '$python -m venv' failed; install python3-venv (apt-get install python3-venv)" >&2
    exit 1
  fi
  "$venv/bin/pip" install --quiet --disable-pip-version-check "onnxruntime==$version" >&2
  library="$(find_library)"
fi
if [ -z "$library" ] || [ ! -f "$library" ]; then
  echo "error: onnxruntime $version is installed in $venv but has no capi/libonnxruntime.so.*" >&2
  exit 1
fi
echo "== ONNX Runtime library: $library" >&2
printf 'export ORT_DYLIB_PATH=%q\n' "$library"
