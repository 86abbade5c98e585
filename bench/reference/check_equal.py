#!/usr/bin/env python3
"""Checks that geonet_ref.py computes what the Rust build computes.

    python check_equal.py [--bin target/release/indoor-geonet] [--counts-only] [--work DIR]

1. counts: for several configurations (EfficientNet-Lite0 DepthNet + Lite0 PoseNet among
   them), the totals and every row (name, output shape, parameters) of `indoor-geonet model
   summary` against the PyTorch model; the paper model's totals also against the fixed
   numbers (encoder 23,508,032; DepthNet 32,524,132; PoseNet N=5 1,599,464), the Lite0
   encoder's against the ImageNet file's count without its classifier (2,958,848).
2. predict: a checkpoint from `indoor-geonet model init` loaded into PyTorch; depth of a
   synthetic frame from `indoor-geonet predict` (BN folded, Rust) against PyTorch (eval,
   BN unfolded).
3. odometry: PoseNet + pose_vec_to_matrix through `indoor-geonet odometry` (the second
   pose of a 3/5-image folder is inverse(T_{r->s})).
4. warp: inverse_warp through `indoor-geonet warp` (8-bit output, so compared in levels).
5. train: one `indoor-geonet train` step (wsup, augmentation on, batch 2, initialised from
   a checkpoint) against geonet_ref.optimisation_step on the batch snippet_data.py builds
   for the same seed: the five loss terms and the gradient norm logged at step 1, then the
   weights and BN running statistics the step wrote; and predict on that checkpoint (BN
   statistics no longer trivial).

Exits 1 when a check fails (its tolerance is printed next to it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

PAPER = {"encoder": 23_508_032, "depth": 32_524_132, "pose5": 1_599_464}
# efficientnet_lite0.py's count over the ImageNet file (4,652,008) less the classifier
# (1280*320 + 2*1280 + 1280*1000 + 1000), as src/model/efficientnet.rs's test pins it.
LITE0_ENCODER = 4_652_008 - 409_600 - 2_560 - 1_281_000
FAILURES = []


def report(name: str, ok: bool, detail: str):
    print(f"[{'ok' if ok else 'FAIL'}] {name}: {detail}", flush=True)
    if not ok:
        FAILURES.append(name)


def run(cmd, **kw):
    out = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{out.stderr.strip()}")
    return out.stdout


# ---------------------------------------------------------------------------------------
# 1. parameter counts and layer summary
# ---------------------------------------------------------------------------------------

def snippet_len_of(model_meta):
    """A checkpoint's snippet length (`seq_len` in checkpoints written before the name was unified)."""
    return model_meta.get("snippet_len", model_meta.get("seq_len"))


def rust_summary(binary, encoder, seq_len, pose_encoder="geonet"):
    text = run([binary, "model", "summary", "--encoder", encoder, "--snippet-len", str(seq_len), "--pose-encoder", pose_encoder])
    rows = []
    for line in text.splitlines():
        m = re.match(r"^(\S+)\s+\[([\d, ]+)\]\s+(\d+)$", line.strip())
        if m:
            rows.append((m.group(1), tuple(int(v) for v in m.group(2).split(",")), int(m.group(3))))
    m = re.search(r"DepthNet: (\d+) parameters \(encoder (\d+)\), PoseNet: (\d+) parameters", text)
    if not m:
        raise RuntimeError(f"no totals in `model summary` output:\n{text}")
    return rows, tuple(int(v) for v in m.groups())


def torch_summary(encoder, seq_len, pose_encoder="geonet"):
    import torch
    import geonet_ref as g
    model = g.GeoNetModel(encoder, seq_len, pose_encoder=pose_encoder).eval()
    d, p = model.depth, model.pose
    cp = g.count_parameters
    if isinstance(d.encoder, g.LiteEncoder):
        stage = {f"encoder.x{i}": d.encoder.stage_parameters(i) for i in range(5)}
    else:
        stage = {"encoder.x0": cp(d.encoder.conv1) + cp(d.encoder.bn1), "encoder.x1": cp(d.encoder.layer1),
                 "encoder.x2": cp(d.encoder.layer2), "encoder.x3": cp(d.encoder.layer3), "encoder.x4": cp(d.encoder.layer4)}
    rows = []

    def trace(name, x):
        params = stage.get(name, cp(getattr(d, name)) if hasattr(d, name) else 0)
        rows.append(("depth." + name, tuple(x.shape), params))

    with torch.no_grad():
        d(torch.zeros(1, 3, model.height, model.width), trace=trace)
        x = torch.zeros(1, 3 * seq_len, model.height, model.width)
        if p.lite is not None:
            x = p.lite(x)
            rows.append(("pose.lite", tuple(x.shape), cp(p.lite)))
        for i, unit in enumerate(p.convs):
            x = unit(x)
            rows.append((f"pose.convs.{i}", tuple(x.shape), cp(unit)))
        rows.append(("pose.pred", tuple(p.pred(x).shape), cp(p.pred)))
    return rows, (cp(d), cp(d.encoder), cp(p))


def check_counts(binary):
    lite = "efficientnet-lite0"
    configs = [("resnet50", 5, "geonet"), ("resnet50", 3, "geonet"), ("tiny", 3, "geonet"), ("tiny", 5, "geonet"),
               ("resnet18", 5, "geonet"), ("resnet34", 5, "geonet"), (lite, 3, lite), (lite, 5, lite)]
    for encoder, n, pose_encoder in configs:
        r_rows, r_tot = rust_summary(binary, encoder, n, pose_encoder)
        t_rows, t_tot = torch_summary(encoder, n, pose_encoder)
        diff = [f"{a} vs {b}" for a, b in zip(r_rows, t_rows) if a != b]
        if len(r_rows) != len(t_rows):
            diff.append(f"{len(r_rows)} rows vs {len(t_rows)}")
        label = f"{encoder} N={n}" + (f" (pose {pose_encoder})" if pose_encoder != "geonet" else "")
        report(f"counts {label}", r_tot == t_tot and not diff,
               f"Rust DepthNet {r_tot[0]:,} (encoder {r_tot[1]:,}) PoseNet {r_tot[2]:,}; PyTorch {t_tot[0]:,} ({t_tot[1]:,}) {t_tot[2]:,}; "
               f"{len(r_rows)} summary rows (name, shape, params) {'all equal' if not diff else 'differ: ' + '; '.join(diff[:3])}")
        if encoder == "resnet50" and n == 5:
            want = (PAPER["depth"], PAPER["encoder"], PAPER["pose5"])
            report("counts resnet50 N=5 vs the pinned numbers", t_tot == want, f"{t_tot} vs {want}")
        if encoder == lite and n == 3:
            report("counts efficientnet-lite0 encoder vs the ImageNet file's", t_tot[1] == LITE0_ENCODER, f"{t_tot[1]:,} vs {LITE0_ENCODER:,}")


# ---------------------------------------------------------------------------------------
# 2-4. predict, odometry, warp
# ---------------------------------------------------------------------------------------

def read_png(path):
    import numpy as np
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0


def check_predict(binary, work, ckpt, image, label, fold_too=True):
    import numpy as np
    import torch
    import geonet_ref as g
    out = os.path.join(work, f"pred_{label}")
    run([binary, "predict", "--checkpoint", ckpt, "--input", image, "--out", out, "--outputs", "npy", "--quiet"])
    rust = np.load(os.path.join(out, os.path.splitext(os.path.basename(image))[0] + ".npy"))
    model, meta = g.load_checkpoint(ckpt)
    model.eval()
    img = read_png(image)
    assert img.shape[:2] == (model.height, model.width), "the check image must have the model's size (no resize)"
    x = torch.from_numpy(img.transpose(2, 0, 1)).unsqueeze(0) * 2.0 - 1.0
    with torch.inference_mode():
        ours = model.predict_depth(x)[0, 0].numpy()
        model.fold_()
        folded = model.predict_depth(x)[0, 0].numpy()
    diff = np.abs(ours - rust)
    rel = diff / np.abs(rust)
    ok = rel.max() < 1e-4
    report(f"predict {label}", ok, f"depth {rust.min():.4f}..{rust.max():.4f} m: max |torch - rust| {diff.max():.3e} m, max relative {rel.max():.3e} "
           f"(tolerance 1e-4 relative); torch with BN folded vs rust: max {np.abs(folded - rust).max():.3e} m")
    return diff.max()


def check_odometry(binary, work, ckpt, frames, calibration, label):
    import numpy as np
    import shutil
    import torch
    import geonet_ref as g
    model, meta = g.load_checkpoint(ckpt)
    n = snippet_len_of(meta["model"])
    folder = os.path.join(work, f"odo_{label}")
    os.makedirs(folder, exist_ok=True)
    for i, f in enumerate(frames[:n]):
        shutil.copy(f, os.path.join(folder, f"{i:06d}.png"))
    shutil.copy(calibration, os.path.join(folder, "calibration.txt"))
    out = os.path.join(work, f"odo_{label}_out")
    run([binary, "odometry", "--checkpoint", ckpt, "--input", folder, "--format", "folder", "--out", out])
    lines = open(os.path.join(out, "trajectory.kitti")).read().split("\n")
    rust = np.array([float(v) for v in lines[1].split()]).reshape(3, 4)
    model.eval()
    imgs = [torch.from_numpy(read_png(os.path.join(folder, f"{i:06d}.png")).transpose(2, 0, 1)) * 2.0 - 1.0 for i in range(n)]
    r = n // 2
    snippet = torch.cat([imgs[r]] + [imgs[i] for i in range(n) if i != r], 0).unsqueeze(0)
    with torch.inference_mode():
        vecs = model.pose.forward_stacked(snippet)[0]  # [N-1, 6]
    t = g.pose_vec_to_matrix(vecs[r:r + 1].double())[0]
    ours = torch.linalg.inv(t)[:3].numpy()
    diff = np.abs(ours - rust).max()
    scale = np.abs(vecs[r].numpy()).max()
    report(f"odometry {label}", diff < 1e-6 + 1e-4 * scale,
           f"pose vector {np.array2string(vecs[r].numpy(), precision=6)}; max |torch - rust| of inverse(T) {diff:.3e} (tolerance 1e-6 + 1e-4 * max|pose|)")


def check_warp(binary, work, source, depth_png_units=None):
    import numpy as np
    import torch
    import geonet_ref as g
    from PIL import Image
    src = read_png(source)
    h, w = src.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = (1.5 + 0.8 * np.sin(xx / 23.0) * np.cos(yy / 17.0) + 0.004 * xx).astype(np.float32)
    depth[5:9, 10:20] = 0.0  # a hole
    dpath = os.path.join(work, "warp_depth.npy")
    np.save(dpath, depth)
    pose = [0.05, -0.02, 0.08, 0.02, -0.03, 0.015]
    k = [180.0, 175.0, (w - 1) / 2.0 + 3.0, (h - 1) / 2.0 - 2.0]
    out, mask = os.path.join(work, "warp.png"), os.path.join(work, "warp_mask.png")
    run([binary, "warp", "--source", source, "--depth", dpath, "--pose", " ".join(map(str, pose)),
         "--intrinsics", " ".join(map(str, k)), "--out", out, "--mask", mask])
    rust_img = np.asarray(Image.open(out).convert("RGB"), dtype=np.float32)
    rust_mask = np.asarray(Image.open(mask).convert("L")) > 127
    has = (depth > 0).astype(np.float32)
    filled = np.where(depth > 0, depth, 1.0)
    kt = torch.tensor([[[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]]], dtype=torch.float32)
    pm = g.pose_vec_to_matrix(torch.tensor([pose], dtype=torch.float64)).float()
    wr = g.inverse_warp(torch.from_numpy(src.transpose(2, 0, 1)).unsqueeze(0), torch.from_numpy(filled)[None, None], pm, kt)
    valid = wr.valid[0, 0].numpy() * has
    ours = (wr.image[0].numpy() * valid).transpose(1, 2, 0)
    ours8 = np.round(np.clip(ours, 0, 1) * 255.0)
    level = np.abs(ours8 - rust_img)
    mask_diff = int((rust_mask != (valid > 0)).sum())
    report("warp", level.max() <= 1 and mask_diff == 0,
           f"{int((valid > 0).sum())} valid pixels of {h * w}; mask differs at {mask_diff} pixels; 8-bit output differs by at most {int(level.max())} level(s), "
           f"{int((level > 0).sum())} of {level.size} values by 1 (tolerance: 1 level, identical masks)")


# ---------------------------------------------------------------------------------------
# 5. one training step
# ---------------------------------------------------------------------------------------

def check_train(binary, work, ckpt, data, batch_size, label, threads=2):
    import numpy as np
    import torch
    import geonet_ref as g
    import snippet_data as sd
    from safetensors.torch import load_file
    import shutil
    run_dir = os.path.join(work, f"train_{label}")
    shutil.rmtree(run_dir, ignore_errors=True)
    sets = {"mode": '"wsup"', "data": json.dumps(data), "out_dir": json.dumps(run_dir), "init_from": json.dumps(ckpt),
            "batch_size": str(batch_size), "max_steps": "1", "log_every": "1", "threads": str(threads), "augment": "true", "seed": "0"}
    meta = g.read_checkpoint_meta(ckpt)["model"]
    sets.update({"model.encoder": json.dumps(meta["depth"]["encoder"]), "model.snippet_len": str(snippet_len_of(meta))})
    cmd = [binary, "train", "--quiet"]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={v}"]
    run(cmd)
    log = [json.loads(l) for l in open(os.path.join(run_dir, "log.jsonl")) if l.strip()]
    step1 = next(e for e in log if e.get("kind") == "train" and e["step"] == 1)

    torch.manual_seed(0)
    model, _ = g.load_checkpoint(ckpt)
    model.train()
    # The Rust optimiser's betas and epsilon are f32 (0.9 -> 0.8999999761581421, ...).
    f32 = lambda v: float(np.float32(v))
    optim = torch.optim.Adam(model.parameters(), lr=2e-4, betas=(f32(0.9), f32(0.999)), eps=f32(1e-8))
    ds = sd.BatchDataset(sd.SnippetDataset(data, "train", snippet_len_of(meta)), batch_size, seed=0, epoch=0,
                         augment=sd.Augmentation(), resize_to=(meta["height"], meta["width"]))
    batch = ds[0]
    n = snippet_len_of(meta)
    frames = [batch["frames"][:, i].contiguous() for i in range(n)]
    depth_gt = [batch["depth_m"][:, i:i + 1].contiguous() for i in range(n)] if "depth_m" in batch else None
    config = g.LossConfig()
    terms, grad_norm = g.optimisation_step(model, optim, frames, batch["intrinsics"], config, depth_gt)
    # Adam's first step is lr * g / (|g| + eps), about lr * sign(g): each weight moved by
    # about +-lr, so the step tells the sign of Rust's gradient. f32 gradients of this loss
    # are only accurate to about 1% (PyTorch's own f32 gradient against its f64 one), so
    # near-zero gradients flip sign: the check compares how often Rust's and PyTorch's f32
    # signs disagree with the f64 gradient of the same batch.
    model64, _ = g.load_checkpoint(ckpt)
    model64 = model64.double().train()
    g.batch_losses(model64, [f.double() for f in frames], batch["intrinsics"].double(), config,
                   None if depth_gt is None else [d.double() for d in depth_gt])["total"].backward()
    grads64 = {n: q.grad.detach() for n, q in model64.named_parameters()}
    grad_norm64 = sum(float((q * q).sum()) for q in grads64.values()) ** 0.5
    parts = []
    worst = 0.0
    for name in g.TERM_NAMES + ("grad_norm",):
        r = step1[name]
        t = grad_norm if name == "grad_norm" else terms[name]
        rel = abs(t - r) / max(abs(r), 1e-12)
        worst = max(worst, rel)
        parts.append(f"{name} rust {r:.6g} torch {t:.6g}")
    r_gn = step1["grad_norm"]
    report(f"train step {label} (loss terms, grad norm)", worst < 1e-3,
           f"batch {[f'{s}/{i}' for s, i in batch['ids']]}: " + "; ".join(parts) + f"; max relative difference {worst:.2e} (tolerance 1e-3); "
           f"grad norm in f64 (PyTorch) {grad_norm64:.6g}: relative error of Rust {abs(r_gn - grad_norm64) / grad_norm64:.1e}, of PyTorch f32 {abs(grad_norm - grad_norm64) / grad_norm64:.1e}")

    after = {g.burn_to_torch_name(k): v for k, v in load_file(os.path.join(run_dir, "model.safetensors")).items()}
    before = {g.burn_to_torch_name(k): v for k, v in load_file(ckpt).items()}
    state = model.state_dict()
    lr = 2e-4
    w_diff, moved, far, total, flips_t, flips_r, counted = 0.0, 0.0, 0, 0, 0, 0, 0
    for name, p in model.named_parameters():
        d = (p.detach() - after[name]).abs()
        w_diff = max(w_diff, float(d.max()))
        moved = max(moved, float((after[name] - before[name]).abs().max()))
        far += int((d > 0.1 * lr).sum())
        total += d.numel()
        g64 = grads64[name]
        nonzero = g64.abs() > 1e-6 * g64.abs().max()
        sign64 = torch.sign(g64)
        flips_t += int(((torch.sign(p.grad.double()) != sign64) & nonzero).sum())
        flips_r += int(((-torch.sign((after[name] - before[name]).double()) != sign64) & nonzero).sum())
        counted += int(nonzero.sum())
    report(f"train step {label} (weights after Adam)", far <= total // 100 and flips_r <= 3 * flips_t + counted // 10000 + 10,
           f"largest update {moved:.3e} (lr {lr}); {total - far:,} of {total:,} weights within lr/10 of PyTorch's step (max difference {w_diff:.3e}); "
           f"gradient signs disagreeing with the f64 gradient: PyTorch f32 {flips_t:,}, Rust {flips_r:,} of {counted:,} "
           f"(tolerance: 99% of the weights within lr/10; Rust's sign disagreements at most 3x PyTorch's f32 ones + 1 in 10,000 weights)")
    mean_diff, var_biased, var_unbiased = 0.0, 0.0, 0.0
    for name, m in model.named_modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            mean_diff = max(mean_diff, float((m.running_mean - after[name + ".running_mean"]).abs().max()))
            var_unbiased = max(var_unbiased, float((m.running_var - after[name + ".running_var"]).abs().max()))
    # PyTorch updates running_var with the unbiased batch variance, burn with the biased one:
    # recompute the biased update from the step's batch statistics to compare like with like.
    stats = {}
    model_b, _ = g.load_checkpoint(ckpt)
    model_b.train()
    hooks = []
    for name, m in model_b.named_modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            def hook(mod, inp, out, name=name):
                x = inp[0].detach()
                stats[name] = x.var(dim=(0, 2, 3), unbiased=False)
            hooks.append(m.register_forward_hook(hook))
    with torch.no_grad():
        g.batch_losses(model_b, frames, batch["intrinsics"], config, depth_gt)
    for name, m in model_b.named_modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            biased = before[name + ".running_var"] * 0.9 + stats[name] * 0.1
            var_biased = max(var_biased, float((biased - after[name + ".running_var"]).abs().max()))
    report(f"train step {label} (BN running statistics)", mean_diff < 1e-4 and var_biased < 1e-4,
           f"running_mean max diff {mean_diff:.3e}; running_var max diff {var_unbiased:.3e} against PyTorch's update (unbiased batch variance), "
           f"{var_biased:.3e} against the same update with the biased variance, which burn uses (tolerance 1e-4)")
    return os.path.join(run_dir, "model.safetensors")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bin", default=os.environ.get("INDOOR_GEONET", "target/release/indoor-geonet"))
    p.add_argument("--counts-only", action="store_true", help="only the parameter counts and layer summaries")
    p.add_argument("--work", help="folder for the checkpoints, images and runs (default: a temporary folder)")
    p.add_argument("--skip-resnet50", action="store_true", help="only the tiny encoder in the checkpoint checks")
    args = p.parse_args()
    import torch
    torch.set_num_threads(int(os.environ.get("CHECK_THREADS", "2")))
    check_counts(args.bin)
    if not args.counts_only:
        work = args.work or tempfile.mkdtemp(prefix="geonet-check-")
        os.makedirs(work, exist_ok=True)
        b = args.bin
        synth = os.path.join(work, "synth")
        if not os.path.exists(os.path.join(synth, "rgb.txt")):
            run([b, "synth", "--out", synth, "--frames", "24", "--seed", "3"])
        frames = sorted(os.path.join(synth, "rgb", f) for f in os.listdir(os.path.join(synth, "rgb")))
        calib = os.path.join(synth, "calibration.txt")
        configs = [("tiny", 3)] + ([] if args.skip_resnet50 else [("resnet50", 5)])
        for encoder, n in configs:
            label = f"{encoder}_n{n}"
            ckpt = os.path.join(work, f"init_{label}.safetensors")
            run([b, "model", "init", "--encoder", encoder, "--snippet-len", str(n), "--out", ckpt])
            check_predict(b, work, ckpt, frames[7], f"{label} (fresh init)")
            check_odometry(b, work, ckpt, frames[4:4 + 2 * n:2], calib, label)
        check_warp(b, work, frames[10])
        for encoder, n, bs in [("tiny", 3, 2)] + ([] if args.skip_resnet50 else [("resnet50", 5, 1)]):
            label = f"{encoder}_n{n}"
            data = os.path.join(work, f"prepared_n{n}")
            if not os.path.exists(os.path.join(data, "train.txt")):
                run([b, "prepare", "--input", synth, "--out", data, "--snippet-len", str(n)])
            trained = check_train(b, work, os.path.join(work, f"init_{label}.safetensors"), data, bs, label)
            check_predict(b, work, trained, frames[7], f"{label} (after one training step)")
        print(f"work folder: {work}")
    if FAILURES:
        print(f"{len(FAILURES)} check(s) failed: {', '.join(FAILURES)}")
        sys.exit(1)
    print("all checks passed")


if __name__ == "__main__":
    main()
