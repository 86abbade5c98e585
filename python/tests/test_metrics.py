"""Depth and trajectory metrics from Python against `eval --json`."""

import json

import numpy as np
import pytest

import indoor_geonet as ig


def _depth_pair(rng, n=3, h=12, w=16):
    gt = rng.uniform(0.5, 6.0, size=(n, h, w)).astype(np.float32)
    gt[0, :2] = 0.0  # no depth there
    gt[1, 3, 4] = np.nan
    pred = (gt * rng.uniform(0.7, 1.4, size=gt.shape)).astype(np.float32) * np.float32(1.7)
    pred[np.isnan(pred) | (pred == 0)] = 1.0
    return pred, gt


@pytest.mark.parametrize("scaling", ["none", "median"])
def test_depth_metrics_equal_eval_depth_json(cli, workdir, scaling):
    pred, gt = _depth_pair(np.random.default_rng(1))
    np.save(workdir / f"pred_{scaling}.npy", pred)
    np.save(workdir / f"gt_{scaling}.npy", gt)
    expected = json.loads(cli("eval", "depth", "--pred", workdir / f"pred_{scaling}.npy", "--gt", workdir / f"gt_{scaling}.npy",
                              "--scaling", scaling, "--max-depth", 5.0, "--json"))
    got = ig.evaluate_depth(pred, gt, median_scaling=scaling == "median", max_depth=5.0)
    assert got == expected
    assert got["count"] == 3 and 0 < got["abs_rel"] < 1


def test_depth_metrics_of_a_perfect_prediction():
    gt = np.linspace(0.5, 4.0, 48, dtype=np.float32).reshape(6, 8)
    m = ig.evaluate_depth(gt * 3, gt, median_scaling=True)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-7) and m["a1"] == 1.0
    unscaled = ig.evaluate_depth(gt * 2, gt)
    assert unscaled["abs_rel"] == pytest.approx(1.0, rel=1e-6)


def _tum(path, poses, times):
    lines = []
    for t, m in zip(times, poses):
        q = _quaternion(m[:3, :3])
        lines.append(f"{t:.6f} {m[0, 3]:.9f} {m[1, 3]:.9f} {m[2, 3]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    path.write_text("\n".join(lines) + "\n")


def _quaternion(r):
    """(qx, qy, qz, qw) of a rotation matrix (Shepperd, w largest for the small turns here)."""
    w = np.sqrt(max(0.0, 1 + np.trace(r))) / 2
    return ((r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w)


def _rotation(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _trajectory(n, scale, noise, rng):
    poses = []
    for i in range(n):
        m = np.eye(4)
        m[:3, :3] = _rotation(0.05 * i + noise * rng.normal())
        m[:3, 3] = scale * np.array([0.1 * i, 0.01 * np.sin(i), 0.2 * i]) + noise * rng.normal(size=3)
        poses.append(m)
    return np.stack(poses)


def test_trajectory_metrics_equal_eval_trajectory_json(cli, workdir):
    rng = np.random.default_rng(2)
    gt = _trajectory(12, 1.0, 0.0, rng)
    pred = _trajectory(12, 0.5, 0.01, rng)
    times = np.arange(12) / 30.0
    _tum(workdir / "gt.tum", gt, times)
    _tum(workdir / "pred.tum", pred, times)
    for alignment, flag in [("sim3", []), ("se3", ["--se3"])]:
        expected = json.loads(cli("eval", "trajectory", "--pred", workdir / "pred.tum", "--gt", workdir / "gt.tum", *flag, "--json"))
        assert ig.evaluate_trajectory(workdir / "pred.tum", workdir / "gt.tum", alignment=alignment) == expected
        # The same poses as arrays: equal to the text's 9 decimals.
        from_arrays = ig.evaluate_trajectory(pred, gt, alignment=alignment)
        for key, value in expected.items():
            assert from_arrays[key] == pytest.approx(value, rel=1e-6, abs=1e-8), key
    sim3 = ig.evaluate_trajectory(pred, gt)
    assert sim3["scale"] == pytest.approx(2.0, rel=0.05) and sim3["ate_rmse"] < 0.05
