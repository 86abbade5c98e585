#!/usr/bin/env python3
"""Times the cases of `indoor-geonet bench` (src/bench.rs) in PyTorch, each in a fresh
subprocess so that its peak memory is its own.

    python bench.py [--cases a,b] [--iterations 3] [--threads 2] [--out ref.json] [--data DIR]

One warm-up, then the median of --iterations timed iterations (the sorted list's element
len/2, as src/bench.rs takes it). Each case also reports its GFLOP per iteration as
torch.utils.flop_counter.FlopCounterMode counts them (convolutions and matrix products,
forward, plus backward for the loss and training cases; element-wise ops, pooling,
interpolation and grid_sample are not counted), measured after the timing so that it does
not change peak_mib.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))

# The names of src/bench.rs CASES (data_loading needs --data).
CASES = [
    "depth_infer_resnet50_b1",
    "depth_infer_resnet50_b4",
    "depth_infer_tiny_b1",
    "depth_infer_tiny_b4",
    "depth_infer_resnet50_b1_bf16",
    "depth_infer_resnet50_b4_bf16",
    "depth_infer_tiny_b1_bf16",
    "depth_infer_tiny_b4_bf16",
    "depth_infer_lite0_b1",
    "loss_layer_fwd_bwd",
    "train_step_resnet50_n5_b4",
    "train_step_tiny_n3_b4",
    "train_step_resnet50_n5_b4_bf16",
    "train_step_tiny_n3_b4_bf16",
    "train_step_lite0_n3_b4",
    "train_step_tiny_n3_b4_48x64",
    "train_step_tiny_n3_b4_96x128",
    "train_step_lite0_n3_b4_96x128",
    "adam_step_resnet50_n5",
    "sgemm_2048",
]
DATA_CASE = "data_loading"
H, W = 144, 256
# The sgemm_2048 case: one 2048x2048 by 2048x2048 product, the machine's practical ceiling.
SGEMM_N = 2048


def case_size(case: str):
    """src/bench case_size: (height, width) of a case, from a `_HxW` suffix, else 144x256."""
    last = case.rsplit("_", 1)[-1]
    if "x" in last and all(part.isdigit() for part in last.split("x", 1)):
        h, w = last.split("x", 1)
        return int(h), int(w)
    return H, W


def peak_mib():
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mib():
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def worker_peak_mib(loader):
    """Largest VmHWM among the DataLoader's (persistent) worker processes."""
    it = getattr(loader, "_iterator", None)
    best = None
    for w in getattr(it, "_workers", []) or []:
        try:
            for line in open(f"/proc/{w.pid}/status"):
                if line.startswith("VmHWM:"):
                    v = int(line.split()[1]) / 1024.0
                    best = v if best is None else max(best, v)
        except OSError:
            pass
    return best


def case_model(case: str):
    """src/bench.rs case_model: (encoder, N, pose encoder) of a depth_infer_* or train_step_*
    case: ResNet-50 with N = 5, the tiny encoder with N = 3, or EfficientNet-Lite0 for
    DepthNet and PoseNet with N = 3."""
    if "resnet50" in case:
        return "resnet50", 5, "geonet"
    if "lite0" in case:
        return "efficientnet-lite0", 3, "efficientnet-lite0"
    return "tiny", 3, "geonet"


def timed(iterations: int, f):
    f()
    t = []
    for _ in range(iterations):
        s = time.perf_counter()
        f()
        t.append(time.perf_counter() - s)
    t.sort()
    return t[len(t) // 2]


def conv_backward_flop(grad_out_shape, x_shape, w_shape, _bias, _stride, _padding, _dilation, transposed, _output_padding, _groups,
                       output_mask, out_shape=None, **kwargs) -> int:
    """The products of aten.convolution_backward: the input gradient and the weight gradient
    each as many as the forward. PyTorch's own formula counts the weight gradient of a
    grouped convolution as if it were not grouped (`groups` times too many: up to 1152x for
    EfficientNet-Lite0's depthwise convolutions); for groups = 1 both give the same count."""
    from torch.utils.flop_counter import conv_flop_count
    return conv_flop_count(x_shape, w_shape, grad_out_shape, transposed) * (int(output_mask[0]) + int(output_mask[1]))


def count_gflop(f) -> float:
    import torch
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False, custom_mapping={torch.ops.aten.convolution_backward: conv_backward_flop}) as counter:
        f()
    return counter.get_total_flops() / 1e9


def run_case(case: str, iterations: int, threads: int, data: str | None, fold_bn: bool, data_batches: int, workers: int, augment: bool,
             adam_impl: str = "default"):
    import torch
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    sys.path.insert(0, HERE)
    import geonet_ref as g

    # Resident memory of the interpreter with torch imported, before the case builds anything.
    extra = {"import_rss_mib": rss_mib()}
    if case.startswith("depth_infer_"):
        encoder, n, pose_encoder = case_model(case)
        b = 4 if "_b4" in case else 1
        # `_bf16`: CPU autocast to bfloat16 (convolutions in bf16 through oneDNN, on AMX
        # where the CPU has it), the counterpart of `predict --precision bf16`.
        bf16 = case.endswith("_bf16")
        # Both networks built (and folded) as the Rust case does; only DepthNet runs.
        model = g.GeoNetModel(encoder, n, H, W, pose_encoder=pose_encoder).eval()
        if fold_bn:
            model.fold_()
        x = torch.rand(b, 3, H, W) * 2.0 - 1.0

        def step():
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                model.predict_depth(x).float().numpy().copy()

        seconds, samples = timed(iterations, step), b
        peak = peak_mib()
        gflop = count_gflop(step)
        extra["bn_folded"] = fold_bn
        extra["autocast_bf16"] = bf16
    elif case == "loss_layer_fwd_bwd":
        n, b = 5, 4
        frames, k_full = g.snippet_batch(n, b, H, W)
        config = g.LossConfig()

        def step():
            scales = []
            for k in range(4):
                size = (H >> k, W >> k)
                fr = [f if k == 0 else torch.nn.functional.adaptive_avg_pool2d(f, size) for f in frames]
                disps = [(torch.rand(b, 1, *size) * 0.8 + 0.2).requires_grad_() for _ in range(n)]
                scales.append(g.ScaleBatch(fr, disps, g.intrinsics_at_scale(k_full, k)))
            poses = [g.pose_vec_to_transform((torch.rand(b, 6) * 0.04 - 0.02).requires_grad_()) for _ in range(n - 1)]
            g.total_loss(scales, poses, config)["total"].backward()

        seconds, samples = timed(iterations, step), b
        peak = peak_mib()
        gflop = count_gflop(step)
    elif case.startswith("train_step_") and case in CASES:
        encoder, n, pose_encoder = case_model(case)
        bf16 = case.endswith("_bf16")
        extra["autocast_bf16"] = bf16
        h, w = case_size(case)
        extra["size"] = [h, w]
        model = g.GeoNetModel(encoder, n, h, w, pose_encoder=pose_encoder).train()
        optim = g.make_adam(model, 2e-4, adam_impl)
        extra["adam"] = adam_impl
        frames, k_full = g.snippet_batch(n, 4, h, w)
        config = g.LossConfig()
        if (h, w) != (H, W):
            # The recipe's step at its own size (docs/7scenes/recipe.toml): the loss at the
            # finest scale only, smoothness weight 0.05 (src/bench.rs case_loss).
            config.num_scales = 1
            config.smoothness_weight = 0.05

        def step():
            g.optimisation_step(model, optim, frames, k_full, config, bf16=bf16)

        seconds, samples = timed(iterations, step), 4
        peak = peak_mib()

        def fwd_bwd():
            model.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                terms = g.batch_losses(model, frames, k_full, config)
            terms["total"].backward()

        gflop = count_gflop(fwd_bwd)
    elif case == "adam_step_resnet50_n5":
        # The optimizer update alone for every trainable parameter of the paper's model
        # (DepthNet ResNet-50 + PoseNet N = 5, 34.1M), gradients U(-1e-3, 1e-3) drawn before
        # timing, one set per iteration and the warm-up (src/bench.rs).
        model = g.GeoNetModel("resnet50", 5, H, W).train()
        optim = g.make_adam(model, 2e-4, adam_impl)
        params = list(model.parameters())
        pool = [[torch.rand_like(p) * 2e-3 - 1e-3 for p in params] for _ in range(iterations + 1)]

        def step():
            for p, grad in zip(params, pool.pop()):
                p.grad = grad
            optim.step()

        seconds, samples = timed(iterations, step), 1
        peak = peak_mib()
        gflop = 0.0
        extra["adam"] = adam_impl
    elif case == "sgemm_2048":
        # The machine's practical ceiling for the convolutions' products (src/bench.rs).
        a = torch.rand(SGEMM_N, SGEMM_N) * 2.0 - 1.0
        b = torch.rand(SGEMM_N, SGEMM_N) * 2.0 - 1.0

        def step():
            torch.mm(a, b).sum().item()

        seconds, samples = timed(iterations, step), 1
        peak = peak_mib()
        gflop = 2.0 * SGEMM_N ** 3 / 1e9
    elif case == DATA_CASE:
        # src/bench.rs data_loading: the train split in batches of 4 with GeoNet's
        # augmentation, min(8, batches per epoch) batches per iteration (a new epoch, i.e. a
        # new shuffle, each time), reported as seconds per batch.
        if not data:
            raise SystemExit("data_loading needs --data DIR (a prepared snippet dataset; run.sh makes one)")
        import snippet_data as sd
        loader, ds, sampler = sd.make_loader(data, batch_size=4, workers=workers, augment=augment,
                                             batches=data_batches if data_batches > 0 else 8)
        if sampler.batches == 0:
            raise SystemExit("data_loading: the dataset has fewer than 4 training snippets")
        epoch = [0]

        def step():
            epoch[0] += 1
            sampler.epoch = epoch[0]
            for _ in loader:
                pass

        seconds, samples = timed(iterations, step) / sampler.batches, 4
        peak = peak_mib()
        gflop = 0.0
        extra["batches"] = sampler.batches
        extra["workers"] = workers
        extra["augment"] = augment
        extra["peak_mib_worker"] = worker_peak_mib(loader)
    else:
        raise SystemExit(f"unknown case {case!r}; expected one of {', '.join(CASES + [DATA_CASE])}")
    return {
        "case": case,
        "seconds": seconds,
        "iterations": iterations,
        "samples": samples,
        "peak_mib": peak,
        "threads": torch.get_num_threads(),
        "gflop": gflop,
        "torch_version": torch.__version__,
        **extra,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", default="", help="comma-separated cases (default: all; data_loading only with --data)")
    p.add_argument("--iterations", type=int, default=3, help="timed iterations per case after one warm-up (median reported)")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (and OMP/MKL threads) of each case")
    p.add_argument("--out", help="also write the results as JSON here")
    p.add_argument("--data", help="a prepared snippet dataset (indoor-geonet prepare) for the data_loading case")
    p.add_argument("--data-batches", type=int, default=8, help="data_loading: batches of 4 per iteration, at most the epoch's (default 8, as src/bench.rs)")
    p.add_argument("--workers", type=int, default=2, help="data_loading: DataLoader worker processes")
    p.add_argument("--no-augment", action="store_true", help="data_loading: without GeoNet's augmentation")
    p.add_argument("--fold-bn", action="store_true", help="depth_infer cases: fold batch norms into the convs first (as the Rust does)")
    p.add_argument("--adam", choices=["default", "foreach", "fused"], default="default",
                   help="torch.optim.Adam implementation of the training and Adam cases (default: PyTorch's choice, the per-tensor loop on CPU)")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    iterations = max(1, args.iterations)
    if args.child:
        r = run_case(args.child, iterations, args.threads, args.data, args.fold_bn, args.data_batches, args.workers, not args.no_augment, args.adam)
        print(json.dumps(r))
        return
    cases = [c for c in args.cases.split(",") if c] or (CASES + [DATA_CASE])
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    results = []
    print(f"{'case':<28} {'seconds':>10} {'samples/s':>12} {'peak MiB':>10} {'GFLOP':>9}", flush=True)
    known = CASES + [DATA_CASE]
    for c in [c for c in cases if c not in known]:
        print(f"bench.py: no PyTorch version of case {c!r}: skipped (known: {', '.join(known)})", file=sys.stderr)
    for case in [c for c in cases if c in known]:
        if case == DATA_CASE and not args.data:
            print("bench.py: data_loading needs --data DIR: skipped", file=sys.stderr)
            continue
        cmd = [sys.executable, os.path.abspath(__file__), "--child", case, "--iterations", str(iterations), "--threads", str(args.threads),
               "--data-batches", str(args.data_batches), "--workers", str(args.workers), "--adam", args.adam]
        if args.data:
            cmd += ["--data", args.data]
        if args.no_augment:
            cmd.append("--no-augment")
        if args.fold_bn:
            cmd.append("--fold-bn")
        case_env = env
        if case == DATA_CASE:
            # The parallelism is the DataLoader's worker processes (as the Rust's is its rayon
            # threads): one BLAS thread each, else OpenBLAS threads oversubscribe the cores
            # (2-3x slower on 2 cores).
            case_env = dict(env, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        out = subprocess.run(cmd, env=case_env, capture_output=True, text=True)
        if out.returncode != 0:
            sys.exit(f"case {case} failed:\n{out.stderr.strip()}")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{r['case']:<28} {r['seconds']:>10.4f} {r['samples'] / r['seconds']:>12.2f} {r['peak_mib']:>10.0f} {r['gflop']:>9.2f}", flush=True)
        results.append(r)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
