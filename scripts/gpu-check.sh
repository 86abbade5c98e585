#!/usr/bin/env bash
# The GPU check: on a machine with a GPU and this repository, run burn's wgpu backend
# against the CPU backend (depth, one training step's losses and gradients, checkpoints
# carried across: `bench --compare-device`), then time the benchmark cases at the
# paper's setting on the GPU and on the CPU, and write summary.json and summary.md.
#
#   scripts/gpu-check.sh [OUT_DIR]          (default: $OUT, else gpu-check-out)
#
# The binary: $GPU_CHECK_BIN, else dist/indoor-geonet-wgpu (build it where the
# crates are at hand with `scripts/gpu-check.sh --build-dist`, and carry `dist` to a
# machine without network), else `cargo build --release --features wgpu --offline`.
# $GPU_CHECK_DEVICE picks the device (default `wgpu`, wgpu's choice of adapter;
# `wgpu:cpu` runs the same check on a software adapter such as lavapipe);
# $GPU_CHECK_QUICK=1 runs the small cases only (a check of the script itself).
# A machine without a Vulkan loader: put the loader's .deb files in .gl/ (see
# docs/training.md#gpu-backends); they are unpacked first. Every step has its own time
# limit: the three runs stay inside 9 minutes (an offline build first adds up to 7).
set -uo pipefail
# Paths the caller gave, absolute before moving to the repository root.
[ -n "${GPU_CHECK_BIN:-}" ] && GPU_CHECK_BIN="$(realpath -m "$GPU_CHECK_BIN")"
out_arg="${1:-${OUT:-gpu-check-out}}"
[ "$out_arg" != "--build-dist" ] && out_arg="$(realpath -m "$out_arg")"
cd "$(dirname "$0")/.."

if [ "${1:-}" = "--build-dist" ]; then
    cargo build --release --locked --features wgpu || exit 1
    target="${CARGO_TARGET_DIR:-target}"
    mkdir -p dist && cp "$target/release/indoor-geonet" dist/indoor-geonet-wgpu && strip dist/indoor-geonet-wgpu 2>/dev/null
    ls -l dist/indoor-geonet-wgpu
    exit 0
fi

out="$out_arg"
mkdir -p "$out"
# No result of an earlier check may pass for this one's.
rm -f "$out"/compare.json "$out"/bench_gpu.json "$out"/bench_cpu.json "$out"/summary.json "$out"/summary.md "$out"/build.log
device="${GPU_CHECK_DEVICE:-wgpu}"
start=$(date +%s)
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"

# A Vulkan loader where the machine has none.
# (The listing is captured first: `grep -q` would stop reading and, under pipefail,
# fail the pipeline with SIGPIPE.)
libraries="$(ldconfig -p 2>/dev/null || true)"
if ! grep 'libvulkan.so.1' <<<"$libraries" >/dev/null && ls .gl/*.deb >/dev/null 2>&1; then
    for f in .gl/*.deb; do dpkg -x "$f" /; done
    ldconfig
fi
if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ]; then
    export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
fi

bin="${GPU_CHECK_BIN:-}"
if [ -z "$bin" ] && [ -x dist/indoor-geonet-wgpu ]; then
    bin=dist/indoor-geonet-wgpu
fi
if [ -z "$bin" ]; then
    if command -v cargo >/dev/null 2>&1 && timeout 420 cargo build --release --locked --offline --features wgpu >"$out/build.log" 2>&1; then
        bin="${CARGO_TARGET_DIR:-target}/release/indoor-geonet"
    else
        echo "gpu-check: no binary: set GPU_CHECK_BIN, carry dist/indoor-geonet-wgpu, or build offline (see $out/build.log)" >&2
        exit 1
    fi
fi

if [ "${GPU_CHECK_QUICK:-0}" != "0" ]; then
    size=(48 64)
    cases="depth_infer_tiny_b1,train_step_tiny_n3_b4"
    iterations=1
else
    size=(144 256)
    cases="depth_infer_resnet50_b1,depth_infer_resnet50_b4,depth_infer_tiny_b4,train_step_tiny_n3_b4,train_step_resnet50_n5_b4"
    iterations=3
fi

# Each step: its exit status, its output in $out/<name>.txt.
declare -A status
step() {
    local name="$1" limit="$2"
    shift 2
    timeout "$limit" "$@" >"$out/$name.txt" 2>"$out/$name.err"
    status[$name]=$?
    echo "gpu-check: $name exited ${status[$name]} after $(($(date +%s) - start)) s" >&2
}
step compare 150 "$bin" bench --compare-device "$device" --compare-size "${size[@]}" --out "$out/compare.json"
step bench_gpu 240 "$bin" bench --device "$device" --cases "$cases" --iterations "$iterations" --out "$out/bench_gpu.json"
step bench_cpu 150 "$bin" bench --device cpu --cases "$cases" --iterations "$iterations" --out "$out/bench_cpu.json"
# Data-parallel training where the machine has several GPUs (docs/training.md): the tiny
# step on the first two discrete GPUs against the first alone; skipped (-1) otherwise.
gpus=$( (nvidia-smi -L 2>/dev/null || true) | grep -c '^GPU ' || true)
if [ "${gpus:-0}" -ge 2 ]; then
    step bench_multi 240 "$bin" bench --devices wgpu:0,wgpu:1 --cases train_step_tiny_n3_b4,train_step_tiny_n3_b4_multi --iterations "$iterations" --out "$out/bench_multi.json"
else
    status[bench_multi]=-1
fi

json_or_null() { if [ -s "$1" ]; then cat "$1"; echo; else echo null; fi; }
adapter=$(grep -h -m1 '^comparing ' "$out/compare.err" 2>/dev/null | sed 's/^comparing //; s/ with .*//')
{
    echo "{"
    echo "  \"device\": \"$device\", \"adapter\": \"${adapter//\"/}\", \"seconds\": $(($(date +%s) - start)),"
    echo "  \"exit\": {\"compare\": ${status[compare]}, \"bench_gpu\": ${status[bench_gpu]}, \"bench_cpu\": ${status[bench_cpu]}, \"bench_multi\": ${status[bench_multi]}},"
    echo "  \"gpus\": ${gpus:-0}, \"bench_multi\": $(json_or_null "$out/bench_multi.json"),"
    echo "  \"compare\": $(json_or_null "$out/compare.json"),"
    echo "  \"bench_gpu\": $(json_or_null "$out/bench_gpu.json"),"
    echo "  \"bench_cpu\": $(json_or_null "$out/bench_cpu.json")"
    echo "}"
} >"$out/summary.json"
{
    echo "# GPU check"
    echo
    echo "Device \`$device\` (${adapter:-no adapter}), $(($(date +%s) - start)) s; exit statuses: compare ${status[compare]}, GPU bench ${status[bench_gpu]}, CPU bench ${status[bench_cpu]}."
    echo
    echo "## The GPU against the CPU"
    echo
    echo '```json'
    json_or_null "$out/compare.json"
    echo '```'
    for part in gpu cpu multi; do
        [ -e "$out/bench_$part.txt" ] || continue
        echo
        echo "## Bench on the ${part^^}"
        echo
        echo '```'
        cat "$out/bench_$part.txt" "$out/bench_$part.err" 2>/dev/null
        echo '```'
    done
} >"$out/summary.md"
echo "gpu-check: wrote $out/summary.json and $out/summary.md" >&2
[ "${status[compare]}" = 0 ] && [ "${status[bench_gpu]}" = 0 ]
