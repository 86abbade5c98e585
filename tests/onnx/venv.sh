#!/usr/bin/env bash
# Creates the virtual environment of the ONNX Runtime check (tests/onnx/check_onnx.py)
# from tests/onnx/requirements.txt and prints its Python's path. The environment goes to
# $ONNX_VENV, default tests/onnx/.venv (git-ignored), where tests/onnx_export.rs finds it;
# an existing one is reused. Needs python3 with venv and pip, and access to PyPI.
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
VENV="${ONNX_VENV:-$HERE/.venv}"
if ! "$VENV/bin/python" -c "import onnxruntime, onnx, numpy" >/dev/null 2>&1; then
    python3 -m venv "$VENV" >&2
    "$VENV/bin/pip" install --quiet --disable-pip-version-check -r "$HERE/requirements.txt" >&2
fi
echo "$VENV/bin/python"
