#!/usr/bin/env bash
# The Python package's tests (docs/python.md): builds the wheel with maturin into the
# cargo target directory (the library's release build is reused: only pyo3 and the
# module are compiled), installs it into a virtual environment of its own
# ($PY_VENV, default /tmp/igt-py-venv, outside the clone so that a second run reuses
# it), checks its type hints with mypy --strict, and runs python/tests with pytest
# against the release binary, which the tests compare the package with (built here if
# missing).
set -euo pipefail
cd "$(dirname "$0")/.."
target="${CARGO_TARGET_DIR:-$PWD/target}"
venv="${PY_VENV:-/tmp/igt-py-venv}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q "maturin==1.16.0" "numpy>=1.21" "pytest>=7" "mypy>=1.10"
cargo build --release --locked --bin indoor-geonet
rm -rf "$target/wheels"
"$venv/bin/maturin" build --release --out "$target/wheels"
"$venv/bin/pip" install -q --force-reinstall --no-deps "$target"/wheels/indoor_geonet-*.whl
# The type hints and the extension's stub, checked strictly.
"$venv/bin/mypy" --strict python/indoor_geonet
INDOOR_GEONET_BIN="$target/release/indoor-geonet" "$venv/bin/python" -m pytest -q python/tests "$@"
