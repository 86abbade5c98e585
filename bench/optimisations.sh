#!/usr/bin/env bash
# Times each optimisation of issue 8 against the path it replaced, on this machine:
#   the dedicated convolution with its fused epilogue (inference, training step), the
#   dedicated training-mode batch norm (training step), batch-norm folding (inference),
#   the dedicated bilinear sampler (loss layer and training step), the fused photometric
#   error, batch norm fused with the residual add and ReLU (training step), the fused Adam
#   (training step), the allocator policy that keeps freed memory (training step), the direct
#   stride-1 convolution for few channels (training step, inference), and, when a second binary built with
#   `cargo build --release --no-default-features` is given as NO_X86_V4, the AVX-512 GEMM.
#   The sampler rows run burn's convolution and batch norm on both sides, since
#   INDOOR_GEONET_GENERIC_KERNELS=1 turns every dedicated kernel off.
# Usage: bench/optimisations.sh [ITERATIONS]   (after `cargo build --release`)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${INDOOR_GEONET:-target/release/indoor-geonet}
ITER=${1:-3}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
[ -x "$BIN" ] || { echo "no $BIN: run cargo build --release first (or set INDOOR_GEONET)" >&2; exit 2; }
seconds() { # binary, case, env assignments...
    local bin=$1 case=$2; shift 2
    env "$@" "$bin" bench --cases "$case" --iterations "$ITER" --out /tmp/igt-opt.json >/dev/null
    python3 -c 'import json,sys; print("%.4f" % json.load(open("/tmp/igt-opt.json"))[0]["seconds"])'
}
row() { # label, case, before-env, after-env
    local before after
    before=$(seconds "$BIN" "$2" $3)
    after=$(seconds "$BIN" "$2" $4)
    python3 -c "import sys; b,a=float('$before'),float('$after'); print(f'| $1 | \`$2\` | {b:.3f} s | {a:.3f} s | {b/a:.2f}x |')"
}
pair() { # label, case before, case after (the same work in another precision)
    local before after
    before=$(seconds "$BIN" "$2" X=0)
    after=$(seconds "$BIN" "$3" X=0)
    python3 -c "import sys; b,a=float('$before'),float('$after'); print(f'| $1 | \`$2\` -> \`$3\` | {b:.3f} s | {a:.3f} s | {b/a:.2f}x |')"
}
echo "| optimisation | case | before | after | speed-up |"
echo "|---|---|---|---|---|"
row "dedicated convolution + fused epilogue" depth_infer_resnet50_b1 "INDOOR_GEONET_BURN_CONV=1" "X=0"
row "dedicated convolution + fused epilogue" depth_infer_resnet50_b4 "INDOOR_GEONET_BURN_CONV=1" "X=0"
row "dedicated convolution + fused epilogue" depth_infer_tiny_b4 "INDOOR_GEONET_BURN_CONV=1" "X=0"
row "dedicated convolution" train_step_tiny_n3_b4 "INDOOR_GEONET_BURN_CONV=1" "X=0"
row "dedicated batch norm" train_step_tiny_n3_b4 "INDOOR_GEONET_BURN_BN=1" "X=0"
row "batch-norm folding" depth_infer_resnet50_b4 "INDOOR_GEONET_BENCH_NO_FOLD=1" "X=0"
pair "bf16 convolutions on AMX" depth_infer_resnet50_b1 depth_infer_resnet50_b1_bf16
pair "bf16 convolutions on AMX" depth_infer_resnet50_b4 depth_infer_resnet50_b4_bf16
pair "bf16 convolutions on AMX" depth_infer_tiny_b4 depth_infer_tiny_b4_bf16
row "dedicated sampler + photometric kernels" loss_layer_fwd_bwd "INDOOR_GEONET_GENERIC_KERNELS=1" "INDOOR_GEONET_BURN_CONV=1 INDOOR_GEONET_BURN_BN=1"
row "dedicated sampler + photometric kernels" train_step_tiny_n3_b4 "INDOOR_GEONET_GENERIC_KERNELS=1" "INDOOR_GEONET_BURN_CONV=1 INDOOR_GEONET_BURN_BN=1"
row "fused photometric error (SSIM + L1)" loss_layer_fwd_bwd "INDOOR_GEONET_UNFUSED_PHOTOMETRIC=1" "X=0"
row "fused photometric error (SSIM + L1)" train_step_tiny_n3_b4 "INDOOR_GEONET_UNFUSED_PHOTOMETRIC=1" "X=0"
row "batch norm + residual + ReLU fused" train_step_tiny_n3_b4 "INDOOR_GEONET_UNFUSED_BN_RELU=1" "X=0"
row "fused Adam" adam_step_resnet50_n5 "INDOOR_GEONET_BURN_ADAM=1" "X=0"
row "allocator keeps freed memory" train_step_tiny_n3_b4 "INDOOR_GEONET_DEFAULT_MALLOC=1" "X=0"
row "direct convolution (stride 1, few channels)" train_step_tiny_n3_b4 "INDOOR_GEONET_NO_DIRECT=1" "X=0"
row "direct convolution (stride 1, few channels)" depth_infer_tiny_b4 "INDOOR_GEONET_NO_DIRECT=1" "X=0"
row "direct convolution (stride 1, few channels)" depth_infer_resnet50_b4 "INDOOR_GEONET_NO_DIRECT=1" "X=0"
row "dedicated max-pool" depth_infer_resnet50_b1 "INDOOR_GEONET_BURN_POOL=1" "X=0"
ITER=1 # the ResNet-50 step takes seconds to tens of seconds
row "dedicated convolution" train_step_resnet50_n5_b4 "INDOOR_GEONET_BURN_CONV=1" "X=0"
row "dedicated batch norm" train_step_resnet50_n5_b4 "INDOOR_GEONET_BURN_BN=1" "X=0"
row "dedicated sampler + photometric kernels" train_step_resnet50_n5_b4 "INDOOR_GEONET_GENERIC_KERNELS=1" "INDOOR_GEONET_BURN_CONV=1 INDOOR_GEONET_BURN_BN=1"
row "fused photometric error (SSIM + L1)" train_step_resnet50_n5_b4 "INDOOR_GEONET_UNFUSED_PHOTOMETRIC=1" "X=0"
row "batch norm + residual + ReLU fused" train_step_resnet50_n5_b4 "INDOOR_GEONET_UNFUSED_BN_RELU=1" "X=0"
row "fused Adam" train_step_resnet50_n5_b4 "INDOOR_GEONET_BURN_ADAM=1" "X=0"
row "allocator keeps freed memory" train_step_resnet50_n5_b4 "INDOOR_GEONET_DEFAULT_MALLOC=1" "X=0"
row "direct convolution (stride 1, few channels)" train_step_resnet50_n5_b4 "INDOOR_GEONET_NO_DIRECT=1" "X=0"
ITER=${1:-3}
if [ -n "${NO_X86_V4:-}" ]; then
    b=$(seconds "$NO_X86_V4" depth_infer_resnet50_b4 X=0)
    a=$(seconds "$BIN" depth_infer_resnet50_b4 X=0)
    python3 -c "b,a=$b,$a; print(f'| AVX-512 GEMM (x86-v4) | \`depth_infer_resnet50_b4\` | {b:.3f} s | {a:.3f} s | {b/a:.2f}x |')"
fi
