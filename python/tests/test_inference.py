"""Depth, poses, odometry and point clouds from Python against the command line's."""

import struct

import numpy as np

import indoor_geonet as ig
from conftest import frame_paths


def test_depth_equals_predict_npy_bit_for_bit(cli, model, checkpoint, recording, workdir):
    frames = frame_paths(recording)[:3]
    out = workdir / "predict_npy"
    for f in frames:
        cli("predict", "--checkpoint", checkpoint, "--input", f, "--out", out, "--outputs", "npy", "--quiet")
    images = np.stack([ig.read_image(f) for f in frames])
    batch = model.predict_depth(images)
    assert batch.dtype == np.float32 and batch.shape == images.shape[:3]
    for f, depth in zip(frames, batch):
        expected = np.load(out / (f.stem + ".npy"))
        assert expected.dtype == np.float32
        assert np.array_equal(depth, expected), "batch prediction differs from predict's .npy"
    one = model.predict_depth(images[0])
    assert one.shape == images.shape[1:3] and np.array_equal(one, batch[0])
    # Float input in [0, 1]: the same network input to rounding.
    as_float = model.predict_depth(images[0].astype(np.float32) / np.float32(255.0))
    assert np.allclose(as_float, one, rtol=1e-5)
    assert np.all(one > 0)


def test_depth_of_an_image_of_another_size_has_that_size(model):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(37, 71, 3), dtype=np.uint8)
    depth = model.predict_depth(image)
    assert depth.shape == (37, 71) and np.isfinite(depth).all()


def _kitti(path):
    rows = [np.array(line.split(), dtype=np.float64).reshape(3, 4) for line in path.read_text().splitlines() if line.strip()]
    return np.stack([np.vstack([r, [0, 0, 0, 1]]) for r in rows])


def test_odometry_equals_the_cli_trajectory(cli, model, checkpoint, recording, workdir):
    folder = workdir / "frames_folder"
    folder.mkdir()
    paths = frame_paths(recording)
    for i, f in enumerate(paths):
        (folder / f"{i:04d}.png").write_bytes(f.read_bytes())
    out = workdir / "odometry_cli"
    cli("odometry", "--checkpoint", checkpoint, "--input", folder, "--format", "folder", "--intrinsics", "60 60 31.5 23.5",
        "--stride", 2, "--out", out)
    expected = _kitti(out / "trajectory.kitti")
    frames = np.stack([ig.read_image(f) for f in paths])
    got = ig.odometry(model, frames, intrinsics=(60, 60, 31.5, 23.5), stride=2)
    assert got.shape == expected.shape
    assert np.array_equal(got[0], np.eye(4))
    # trajectory.kitti holds 10 significant digits.
    assert np.allclose(got, expected, rtol=1e-8, atol=1e-12)
    # The motion is not nothing: the synthetic camera moves.
    assert np.linalg.norm(got[-1, :3, 3]) > 0


def test_poses_of_a_snippet_are_posenets_step_in_odometry(model, recording):
    paths = frame_paths(recording)
    frames = np.stack([ig.read_image(f) for f in paths[:8]])
    trajectory = ig.odometry(model, frames)
    # Snippet (0, 1, 2): reference 1, neighbours 0 and 2; odometry's first step is
    # T_{1->2}, i.e. world_from_2 = world_from_1 @ inv(T).
    poses = model.predict_poses(frames[0:3])
    assert poses.shape == (2, 4, 4)
    step = np.linalg.inv(trajectory[0]) @ trajectory[1]
    assert np.allclose(np.linalg.inv(step), poses[1], atol=1e-5)
    batch = model.predict_poses(np.stack([frames[0:3], frames[1:4]]))
    assert batch.shape == (2, 2, 4, 4) and np.allclose(batch[0], poses, atol=1e-5)
    for m in batch.reshape(-1, 4, 4):
        r = m[:3, :3]
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-6) and np.allclose(m[3], [0, 0, 0, 1])


def _read_ply(path):
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = int([line for line in data[:end].decode().splitlines() if line.startswith("element vertex")][0].split()[2])
    body = data[end:]
    points = np.empty((count, 3), np.float32)
    colours = np.empty((count, 3), np.uint8)
    for i in range(count):
        x, y, z, r, g, b = struct.unpack_from("<fffBBB", body, i * 15)
        points[i] = (x, y, z)
        colours[i] = (r, g, b)
    return points, colours


def test_point_cloud_equals_predict_ply(cli, model, checkpoint, recording, workdir):
    f = frame_paths(recording)[5]
    out = workdir / "predict_ply"
    cli("predict", "--checkpoint", checkpoint, "--input", f, "--out", out, "--outputs", "ply", "--quiet",
        "--intrinsics", "60 60 31.5 23.5")
    points, colours = _read_ply(out / (f.stem + ".ply"))
    image = ig.read_image(f)
    got_points, got_colours = model.point_cloud(image, intrinsics=np.array([[60, 0, 31.5], [0, 60, 23.5], [0, 0, 1]]))
    assert np.array_equal(got_points, points) and np.array_equal(got_colours, colours)
    # The module function with a depth map given: z is the depth.
    depth = np.full(image.shape[:2], 2.0, np.float32)
    depth[0, 0] = 0.0
    p, c = ig.point_cloud(image, depth, (60, 60, 31.5, 23.5))
    assert p.shape == (image.shape[0] * image.shape[1] - 1, 3) and np.allclose(p[:, 2], 2.0)
    assert np.array_equal(c[0], image[0, 1])
