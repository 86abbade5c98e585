#!/usr/bin/env bash
# Renders a Rerun recording to a PNG with the Rerun viewer itself, headless: the viewer of
# the pip package rerun-sdk (the SDK's version, 0.36.3) on an Xvfb display, drawing with
# Mesa's software Vulkan (lavapipe), and its own --screenshot-to. This is how
# docs/export/rerun-odometry.png was made (then cropped to the views).
#
# Usage: scripts/rerun-screenshot.sh FILE.rrd OUT.png [WIDTHxHEIGHT]
# Needs: python3 with venv and pip, Xvfb (Debian: xvfb), mesa-vulkan-drivers. The viewer's
# environment goes to $RERUN_VENV (default /tmp/rerun-viewer-venv).
set -euo pipefail
[ $# -ge 2 ] || { sed -n '2,9p' "$0"; exit 2; }
VENV="${RERUN_VENV:-/tmp/rerun-viewer-venv}"
if ! [ -x "$VENV/bin/rerun" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --disable-pip-version-check "rerun-sdk==0.36.3"
fi
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
Xvfb :97 -screen 0 1600x1000x24 >/dev/null 2>&1 &
xvfb=$!
trap 'kill $xvfb 2>/dev/null || true' EXIT
sleep 2
# The viewer exits with a non-zero status after --screenshot-to; the file is what counts.
DISPLAY=:97 WGPU_BACKEND=vulkan timeout 180 "$VENV/bin/rerun" "$1" --window-size "${3:-1280x800}" --screenshot-to "$2" >/dev/null 2>&1 || true
[ -s "$2" ] || { echo "no screenshot was written to $2" >&2; exit 1; }
echo "wrote $2"
