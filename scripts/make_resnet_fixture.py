#!/usr/bin/env python3
"""Generate ResNet test fixtures (torchvision state-dict layout) for the Rust tests.

For each small configuration this writes, into tests/fixtures/:

  resnet_<name>_state.safetensors      torchvision-layout state dict with random
                                       weights (float32, num_batches_tracked int64 []),
                                       metadata {"config": <json>}
  resnet_<name>_reference.safetensors  `input` [1, 3, 48, 80] and the eval-mode
                                       features x0..x4 (NCHW float32) computed by the
                                       independent NumPy forward pass below

The forward pass is computed entirely in float64 from the float32 weights and
input; only the stored outputs are cast to float32.

Each configuration uses its own numpy.random.default_rng(1234), so output is
deterministic and re-running the script reproduces byte-identical files.

Usage:  python3 -m pip install numpy safetensors && python3 scripts/make_resnet_fixture.py
"""

import json
import os

import numpy as np
from safetensors.numpy import save_file

SEED = 1234
BN_EPS = 1e-5
INPUT_SHAPE = (1, 3, 48, 80)
NUM_CLASSES = 10

CONFIGS = [
    {
        "name": "basic",
        "block": "basic",
        "expansion": 1,
        "blocks": [1, 1, 1, 1],
        "stem": 16,
        "widths": [16, 32, 64, 128],
        "num_classes": NUM_CLASSES,
    },
    {
        "name": "bottleneck",
        "block": "bottleneck",
        "expansion": 4,
        "blocks": [1, 2, 1, 1],
        "stem": 16,
        "widths": [8, 16, 32, 32],
        "num_classes": NUM_CLASSES,
    },
]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT_DIR = os.path.join(ROOT, "tests", "fixtures")


# --------------------------------------------------------------------------
# NumPy reference operators (float64)
# --------------------------------------------------------------------------

def out_size(n, k, s, p):
    """PyTorch conv / pool output size: floor((n + 2p - k) / s) + 1."""
    return (n + 2 * p - k) // s + 1


def conv2d(x, w, stride=1, padding=0):
    """Cross-correlation like torch.nn.functional.conv2d (no bias, no groups/dilation).

    x: [N, C, H, W], w: [O, C, KH, KW]. Explicit zero padding, then im2col:
    cols[n, c, i, j, oh, ow] = xp[n, c, i + stride*oh, j + stride*ow], and
    out[n, o, oh, ow] = sum_{c,i,j} w[o, c, i, j] * cols[n, c, i, j, oh, ow].
    """
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    n, c, h, wd = x.shape
    o, cw, kh, kw = w.shape
    assert c == cw, (x.shape, w.shape)
    oh = out_size(h, kh, stride, padding)
    ow = out_size(wd, kw, stride, padding)
    xp = np.zeros((n, c, h + 2 * padding, wd + 2 * padding), dtype=np.float64)
    xp[:, :, padding:padding + h, padding:padding + wd] = x
    cols = np.empty((n, c, kh, kw, oh, ow), dtype=np.float64)
    for i in range(kh):
        for j in range(kw):
            cols[:, :, i, j, :, :] = xp[:, :,
                                        i:i + stride * (oh - 1) + 1:stride,
                                        j:j + stride * (ow - 1) + 1:stride]
    cols = cols.reshape(n, c * kh * kw, oh * ow)        # [N, C*KH*KW, OH*OW]
    wm = w.reshape(o, c * kh * kw)                       # [O, C*KH*KW]
    out = np.einsum("ok,nkp->nop", wm, cols)             # [N, O, OH*OW]
    return out.reshape(n, o, oh, ow)


def conv2d_naive(x, w, stride=1, padding=0):
    """Direct nested-loop convolution, used only to cross-check conv2d."""
    n, c, h, wd = x.shape
    o, _, kh, kw = w.shape
    oh = out_size(h, kh, stride, padding)
    ow = out_size(wd, kw, stride, padding)
    out = np.zeros((n, o, oh, ow), dtype=np.float64)
    for b in range(n):
        for oc in range(o):
            for y in range(oh):
                for xx in range(ow):
                    acc = 0.0
                    for ic in range(c):
                        for i in range(kh):
                            for j in range(kw):
                                iy = y * stride + i - padding
                                ix = xx * stride + j - padding
                                if 0 <= iy < h and 0 <= ix < wd:
                                    acc += float(x[b, ic, iy, ix]) * float(w[oc, ic, i, j])
                    out[b, oc, y, xx] = acc
    return out


def max_pool2d(x, k=3, stride=2, padding=1):
    """Like torch.nn.functional.max_pool2d (padding with -inf, floor mode)."""
    x = np.asarray(x, dtype=np.float64)
    n, c, h, wd = x.shape
    oh = out_size(h, k, stride, padding)
    ow = out_size(wd, k, stride, padding)
    xp = np.full((n, c, h + 2 * padding, wd + 2 * padding), -np.inf, dtype=np.float64)
    xp[:, :, padding:padding + h, padding:padding + wd] = x
    out = np.full((n, c, oh, ow), -np.inf, dtype=np.float64)
    for i in range(k):
        for j in range(k):
            out = np.maximum(out, xp[:, :,
                                     i:i + stride * (oh - 1) + 1:stride,
                                     j:j + stride * (ow - 1) + 1:stride])
    return out


def batch_norm_eval(x, sd, prefix):
    g = sd[prefix + ".weight"].astype(np.float64)
    b = sd[prefix + ".bias"].astype(np.float64)
    m = sd[prefix + ".running_mean"].astype(np.float64)
    v = sd[prefix + ".running_var"].astype(np.float64)
    scale = g / np.sqrt(v + BN_EPS)
    return (x - m[None, :, None, None]) * scale[None, :, None, None] + b[None, :, None, None]


def relu(x):
    return np.maximum(x, 0.0)


def self_test():
    """Hand-checkable cases for conv2d and max_pool2d."""
    # 1) 3x3 input 1..9, all-ones 3x3 kernel, pad 1 -> sums of 3x3 neighbourhoods.
    x = np.arange(1, 10, dtype=np.float64).reshape(1, 1, 3, 3)
    w = np.ones((1, 1, 3, 3))
    expect = np.array([[12, 21, 16],
                       [27, 45, 33],
                       [24, 39, 28]], dtype=np.float64)
    assert np.array_equal(conv2d(x, w, 1, 1)[0, 0], expect)
    # stride 2, pad 1 -> corners of the above
    assert np.array_equal(conv2d(x, w, 2, 1)[0, 0], np.array([[12, 16], [24, 28]]))

    # 2) cross-correlation (not flipped convolution): kernel picks top-left neighbour.
    k = np.zeros((1, 1, 3, 3))
    k[0, 0, 0, 0] = 1.0
    expect = np.array([[0, 0, 0],
                       [0, 1, 2],
                       [0, 4, 5]], dtype=np.float64)
    assert np.array_equal(conv2d(x, k, 1, 1)[0, 0], expect)

    # 3) two input channels, two output channels, 1x1 kernel, stride 2, no pad.
    x2 = np.stack([x[0, 0], 10 * x[0, 0]])[None]            # [1, 2, 3, 3]
    w2 = np.array([[1.0, 0.0], [1.0, -1.0]]).reshape(2, 2, 1, 1)
    y2 = conv2d(x2, w2, 2, 0)
    assert y2.shape == (1, 2, 2, 2)
    assert np.array_equal(y2[0, 0], np.array([[1, 3], [7, 9]]))
    assert np.array_equal(y2[0, 1], -9 * np.array([[1, 3], [7, 9]]))

    # 4) random odd-sized cases vs. the nested-loop reference.
    rng = np.random.default_rng(0)
    for (c, h, wd, o, kk, s, p) in [(3, 7, 9, 4, 7, 2, 3), (2, 5, 6, 3, 3, 2, 1),
                                    (3, 6, 5, 2, 3, 1, 1), (4, 5, 7, 3, 1, 2, 0)]:
        xr = rng.standard_normal((1, c, h, wd))
        wr = rng.standard_normal((o, c, kk, kk))
        a = conv2d(xr, wr, s, p)
        b = conv2d_naive(xr, wr, s, p)
        assert a.shape == b.shape == (1, o, out_size(h, kk, s, p), out_size(wd, kk, s, p))
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12)

    # 5) max pool 3x3 / 2 / pad 1 on a 4x4 (padding is -inf, so negatives survive).
    xm = -np.arange(1, 17, dtype=np.float64).reshape(1, 1, 4, 4)
    # windows (rows/cols clipped to the image): [0..1]x[0..1], [0..1]x[1..3],
    # [1..3]x[0..1], [1..3]x[1..3]; max of negatives = the least-magnitude element.
    assert np.array_equal(max_pool2d(xm)[0, 0], np.array([[-1, -2], [-5, -6]]))
    xm2 = np.arange(1, 26, dtype=np.float64).reshape(1, 1, 5, 5)
    assert np.array_equal(max_pool2d(xm2)[0, 0],
                          np.array([[7, 9, 10], [17, 19, 20], [22, 24, 25]]))

    # 6) the output sizes used by the fixture.
    assert out_size(48, 7, 2, 3) == 24 and out_size(80, 7, 2, 3) == 40
    assert out_size(24, 3, 2, 1) == 12 and out_size(40, 3, 2, 1) == 20
    assert out_size(3, 3, 2, 1) == 2 and out_size(5, 3, 2, 1) == 3
    assert out_size(3, 1, 2, 0) == 2 and out_size(5, 1, 2, 0) == 3
    print("self-test: conv2d / max_pool2d OK")


# --------------------------------------------------------------------------
# State dict construction (torchvision names and order)
# --------------------------------------------------------------------------

def add_conv(sd, rng, name, out_c, in_c, k):
    fan_in = in_c * k * k
    sd[name + ".weight"] = (rng.standard_normal((out_c, in_c, k, k)) *
                            np.sqrt(2.0 / fan_in)).astype(np.float32)


def add_bn(sd, rng, name, c):
    sd[name + ".weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
    sd[name + ".bias"] = (rng.standard_normal(c) * 0.1).astype(np.float32)
    sd[name + ".running_mean"] = (rng.standard_normal(c) * 0.1).astype(np.float32)
    sd[name + ".running_var"] = rng.uniform(0.5, 2.0, c).astype(np.float32)
    sd[name + ".num_batches_tracked"] = np.array(0, dtype=np.int64)


def block_plan(cfg):
    """Yields (prefix, in_c, width, stride, has_downsample) for every block."""
    exp = cfg["expansion"]
    in_c = cfg["stem"]
    for si, (nb, width) in enumerate(zip(cfg["blocks"], cfg["widths"])):
        for bi in range(nb):
            stride = 2 if (si > 0 and bi == 0) else 1
            ds = stride != 1 or in_c != width * exp
            yield f"layer{si + 1}.{bi}", si, in_c, width, stride, ds
            in_c = width * exp


def build_state_dict(cfg, rng):
    sd = {}
    add_conv(sd, rng, "conv1", cfg["stem"], 3, 7)
    add_bn(sd, rng, "bn1", cfg["stem"])
    for prefix, _si, in_c, width, _stride, ds in block_plan(cfg):
        out_c = width * cfg["expansion"]
        if cfg["block"] == "basic":
            add_conv(sd, rng, prefix + ".conv1", width, in_c, 3)
            add_bn(sd, rng, prefix + ".bn1", width)
            add_conv(sd, rng, prefix + ".conv2", width, width, 3)
            add_bn(sd, rng, prefix + ".bn2", width)
        else:
            add_conv(sd, rng, prefix + ".conv1", width, in_c, 1)
            add_bn(sd, rng, prefix + ".bn1", width)
            add_conv(sd, rng, prefix + ".conv2", width, width, 3)
            add_bn(sd, rng, prefix + ".bn2", width)
            add_conv(sd, rng, prefix + ".conv3", out_c, width, 1)
            add_bn(sd, rng, prefix + ".bn3", out_c)
        if ds:
            add_conv(sd, rng, prefix + ".downsample.0", out_c, in_c, 1)
            add_bn(sd, rng, prefix + ".downsample.1", out_c)
    final_c = cfg["widths"][-1] * cfg["expansion"]
    sd["fc.weight"] = (rng.standard_normal((cfg["num_classes"], final_c)) *
                       np.sqrt(1.0 / final_c)).astype(np.float32)
    sd["fc.bias"] = (rng.standard_normal(cfg["num_classes"]) * 0.01).astype(np.float32)
    return sd


# --------------------------------------------------------------------------
# Forward pass (eval mode), returns x0..x4
# --------------------------------------------------------------------------

def forward(cfg, sd, x):
    x = np.asarray(x, dtype=np.float64)
    x = relu(batch_norm_eval(conv2d(x, sd["conv1.weight"], 2, 3), sd, "bn1"))
    feats = {"x0": x}
    x = max_pool2d(x, 3, 2, 1)
    for prefix, si, _in_c, _width, stride, ds in block_plan(cfg):
        identity = x
        if cfg["block"] == "basic":
            y = relu(batch_norm_eval(conv2d(x, sd[prefix + ".conv1.weight"], stride, 1), sd, prefix + ".bn1"))
            y = batch_norm_eval(conv2d(y, sd[prefix + ".conv2.weight"], 1, 1), sd, prefix + ".bn2")
        else:
            y = relu(batch_norm_eval(conv2d(x, sd[prefix + ".conv1.weight"], 1, 0), sd, prefix + ".bn1"))
            y = relu(batch_norm_eval(conv2d(y, sd[prefix + ".conv2.weight"], stride, 1), sd, prefix + ".bn2"))
            y = batch_norm_eval(conv2d(y, sd[prefix + ".conv3.weight"], 1, 0), sd, prefix + ".bn3")
        if ds:
            identity = batch_norm_eval(conv2d(x, sd[prefix + ".downsample.0.weight"], stride, 0),
                                       sd, prefix + ".downsample.1")
        x = relu(y + identity)
        feats[f"x{si + 1}"] = x  # last block of the stage wins
    return feats


# --------------------------------------------------------------------------

def file_size(path):
    return os.path.getsize(path)


def main():
    self_test()
    os.makedirs(OUT_DIR, exist_ok=True)
    for cfg in CONFIGS:
        rng = np.random.default_rng(SEED)
        sd = build_state_dict(cfg, rng)
        inp = rng.uniform(-1.0, 1.0, INPUT_SHAPE).astype(np.float32)
        feats = forward(cfg, sd, inp)

        n, _, h, w = INPUT_SHAPE
        h0, w0 = out_size(h, 7, 2, 3), out_size(w, 7, 2, 3)
        hp, wp = out_size(h0, 3, 2, 1), out_size(w0, 3, 2, 1)
        exp_hw = [(h0, w0), (hp, wp)]
        for _ in range(3):
            exp_hw.append((out_size(exp_hw[-1][0], 3, 2, 1), out_size(exp_hw[-1][1], 3, 2, 1)))
        chans = [cfg["stem"]] + [wd * cfg["expansion"] for wd in cfg["widths"]]
        for i in range(5):
            assert feats[f"x{i}"].shape == (n, chans[i]) + exp_hw[i], (i, feats[f"x{i}"].shape)

        meta = {"config": json.dumps(cfg, sort_keys=True)}
        state_path = os.path.join(OUT_DIR, f"resnet_{cfg['name']}_state.safetensors")
        ref_path = os.path.join(OUT_DIR, f"resnet_{cfg['name']}_reference.safetensors")
        save_file(sd, state_path, metadata=meta)
        ref = {"input": inp}
        for k, v in feats.items():
            ref[k] = np.ascontiguousarray(v.astype(np.float32))
        save_file(ref, ref_path, metadata=meta)

        n_params = sum(int(v.size) for k, v in sd.items() if v.dtype == np.float32)
        print(f"[{cfg['name']}] config: {meta['config']}")
        print(f"  wrote {os.path.relpath(state_path, ROOT)} ({file_size(state_path)} bytes, "
              f"{len(sd)} tensors, {n_params} float32 values)")
        for k, v in sd.items():
            print(f"    {k:40s} {str(v.dtype):8s} {list(v.shape)}")
        print(f"  wrote {os.path.relpath(ref_path, ROOT)} ({file_size(ref_path)} bytes)")
        for k, v in ref.items():
            v64 = v.astype(np.float64)
            print(f"    {k:6s} {list(v.shape)} sum={v64.sum():.6f} mean={v64.mean():.6f} "
                  f"min={v64.min():.6f} max={v64.max():.6f}")
        for path in (state_path, ref_path):
            assert file_size(path) < 1.5e6, path


if __name__ == "__main__":
    main()
