"""Bad input raises a clear exception, never a crash."""

import numpy as np
import pytest

import indoor_geonet as ig


def test_wrong_dtype_and_shape(model):
    with pytest.raises(TypeError, match="uint8"):
        model.predict_depth(np.zeros((48, 64, 3), np.int16))
    with pytest.raises(ValueError, match="H x W x 3"):
        model.predict_depth(np.zeros((48, 64), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        model.predict_depth(np.full((48, 64, 3), 200.0, np.float32))
    with pytest.raises(ValueError, match="finite"):
        model.predict_depth(np.full((48, 64, 3), np.nan, np.float32))
    with pytest.raises(ValueError, match="3 frames"):
        model.predict_poses(np.zeros((5, 48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="at least 3"):
        ig.odometry(model, np.zeros((2, 48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="intrinsics"):
        ig.point_cloud(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), (0, 1, 2, 2))
    with pytest.raises(ValueError, match="the image's size"):
        ig.point_cloud(np.zeros((4, 4, 3), np.uint8), np.ones((4, 5), np.float32), (1, 1, 2, 2))


def test_missing_and_damaged_files(workdir):
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        ig.Model.load(workdir / "missing.safetensors")
    bad = workdir / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ig.Error, match="bad.safetensors"):
        ig.Model.load(bad)
    truncated = workdir / "truncated.png"
    truncated.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 20)
    with pytest.raises(ig.Error, match="truncated.png"):
        ig.read_image(truncated)
    with pytest.raises(FileNotFoundError):
        ig.evaluate_trajectory(workdir / "nope.tum", workdir / "nope2.tum")


def test_bad_options_name_the_field(model, prepared, workdir):
    with pytest.raises(ValueError, match="device"):
        ig.Model.load(workdir / "x.safetensors", device="tpu")
    with pytest.raises(ValueError, match="unknown field `learning_rate`"):
        ig.train({"data": str(prepared), "out_dir": str(workdir / "bad_run"), "optim": {"learning_rate": 1}})
    with pytest.raises(ValueError, match="batch_size"):
        ig.train({"data": str(prepared), "out_dir": str(workdir / "bad_run"), "batch_size": 0})
    with pytest.raises(ValueError, match="stride"):
        ig.prepare(workdir / "nowhere", workdir / "p", stride="often")
    with pytest.raises(ValueError, match="crop"):
        ig.evaluate_depth(np.ones((2, 2)), np.ones((2, 2)), crop="square")
    with pytest.raises(ValueError, match="2 predictions for 1"):
        ig.evaluate_depth(np.ones((2, 3, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        ig.evaluate_trajectory(np.stack([np.eye(4)] * 2), np.stack([np.eye(4)] * 2))
    with pytest.raises(ValueError, match="N x 4 x 4"):
        ig.evaluate_trajectory(np.eye(4), np.eye(4))
