#!/usr/bin/env python3
"""Runs the ONNX files of `indoor-geonet model export` on ONNX Runtime and compares them
with the export's reference set (the same inputs as `predict`, and indoor-geonet's own
outputs for them).

Usage: check_onnx.py EXPORT_DIR [--depth-rtol 1e-4] [--pose-atol 1e-5]

Checks, in order: each file passes onnx.checker (full check, with shape inference); its
metadata names the input size the reference set has; DepthNet's disparity and depth on
every reference frame (batch S*N, then batch 1) are within --depth-rtol relative of the
reference; PoseNet's poses of every snippet (batch S) are within --pose-atol absolute.
Prints the largest differences and a closing JSON line; exits 1 when any check fails.
"""
import argparse
import json
import os
import sys

import numpy as np
import onnx
import onnxruntime as ort


def session(path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(os.environ.get("ORT_THREADS", "2"))
    return ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])


def largest_relative(a, b):
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("export_dir")
    parser.add_argument("--depth-rtol", type=float, default=1e-4)
    parser.add_argument("--pose-atol", type=float, default=1e-5)
    args = parser.parse_args()
    d = args.export_dir
    for name in ("depth_net.onnx", "pose_net.onnx", "reference/frames.npy", "reference/disparity.npy", "reference/depth.npy", "reference/pose.npy"):
        if not os.path.isfile(os.path.join(d, name)):
            print(f"{os.path.join(d, name)}: missing; expected the folder `indoor-geonet model export --out` wrote", file=sys.stderr)
            return 2
    ref = {name: np.load(os.path.join(d, "reference", name + ".npy")) for name in ("frames", "disparity", "depth", "pose")}
    s, n, c, h, w = ref["frames"].shape
    failures = []
    results = {"onnxruntime": ort.__version__, "snippets": int(s), "frames": int(n), "height": int(h), "width": int(w)}

    for name in ("depth_net.onnx", "pose_net.onnx"):
        path = os.path.join(d, name)
        model = onnx.load(path)
        onnx.checker.check_model(model, full_check=True)
        meta = {p.key: p.value for p in model.metadata_props}
        if (meta.get("input_height"), meta.get("input_width")) != (str(h), str(w)):
            failures.append(f"{name}: metadata input size {meta.get('input_height')}x{meta.get('input_width')}, reference {h}x{w}")
        print(f"{name}: opset {model.opset_import[0].version}, {len(model.graph.node)} nodes, "
              f"{sum(int(np.prod(t.dims)) for t in model.graph.initializer)} weights, encoder {meta.get('encoder')}")

    depth = session(os.path.join(d, "depth_net.onnx"))
    images = ref["frames"].reshape(s * n, c, h, w)
    want_disp = ref["disparity"].reshape(s * n, 1, h, w)
    want_depth = ref["depth"].reshape(s * n, 1, h, w)
    disp, dep = depth.run(["disparity", "depth"], {"image": images})
    one_disp, one_depth = depth.run(["disparity", "depth"], {"image": images[:1]})
    results["depth_rel"] = max(largest_relative(dep, want_depth), largest_relative(one_depth, want_depth[:1]))
    results["disparity_rel"] = max(largest_relative(disp, want_disp), largest_relative(one_disp, want_disp[:1]))
    print(f"DepthNet: largest relative difference: depth {results['depth_rel']:.3g}, disparity {results['disparity_rel']:.3g} "
          f"(tolerance {args.depth_rtol:g}; depth range {want_depth.min():.3g}..{want_depth.max():.3g})")
    for key in ("depth_rel", "disparity_rel"):
        if not results[key] <= args.depth_rtol:
            failures.append(f"DepthNet {key} {results[key]:.3g} > {args.depth_rtol:g}")

    pose = session(os.path.join(d, "pose_net.onnx"))
    (got_pose,) = pose.run(["pose"], {"frames": ref["frames"]})
    results["pose_abs"] = float(np.max(np.abs(got_pose - ref["pose"])))
    print(f"PoseNet: largest absolute difference {results['pose_abs']:.3g} (tolerance {args.pose_atol:g}; "
          f"largest |pose| {np.max(np.abs(ref['pose'])):.3g})")
    if not results["pose_abs"] <= args.pose_atol:
        failures.append(f"PoseNet pose_abs {results['pose_abs']:.3g} > {args.pose_atol:g}")

    results["ok"] = not failures
    for f in failures:
        print("FAILED: " + f, file=sys.stderr)
    print(json.dumps(results))
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
