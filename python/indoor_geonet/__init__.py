"""indoor-geonet from Python: depth and camera motion from indoor video.

A thin layer over the Rust library that the ``indoor-geonet`` command line runs: the
same code computes every depth map, pose, metric and training run, here with numpy
arrays in and out. Conventions are the library's (docs/conventions in the repository):

* images: ``uint8`` values 0-255, or floats in [0, 1], ``H x W x 3`` RGB (a batch
  ``N x H x W x 3``); any size (resized to the model's input, depth resized back);
* depth: ``float32`` metres along the camera's z axis, 0 or NaN where there is none;
* camera frame: x right, y down, z forward; poses are 4x4 ``float64`` matrices;
  ``src_from_ref`` maps points in the reference camera's frame into the neighbour's,
  a trajectory holds camera-to-world poses with the first camera as the world;
* intrinsics: ``(fx, fy, cx, cy)`` in pixels, or a 3x3 matrix.

Errors are exceptions with the library's messages: ``ValueError`` for a bad argument
or configuration field, ``FileNotFoundError`` / ``OSError`` for files, ``TypeError``
for a wrong dtype, :class:`Error` for the rest (a file's content, a diverged run, and
internal errors, which never cross into Python as a crash). The long jobs
(:func:`prepare`, :func:`train`, :func:`experiment`) stop at a safe point on Ctrl-C
(training writes a checkpoint first) and raise ``KeyboardInterrupt``.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union, cast

import numpy as np

from . import _native
from ._native import IndoorGeonetError as Error

__all__ = [
    "Error",
    "Model",
    "evaluate_depth",
    "evaluate_trajectory",
    "experiment",
    "odometry",
    "point_cloud",
    "prepare",
    "read_image",
    "train",
]

__version__: str = _native.version()

PathLike = Union[str, "os.PathLike[str]"]
Intrinsics = Union[Sequence[float], np.ndarray]


def _object(text: str) -> Dict[str, Any]:
    """A JSON object from the library (its results are objects)."""
    return cast(Dict[str, Any], json.loads(text))


def read_image(path: PathLike) -> np.ndarray:
    """The image file at ``path`` (PNG or JPEG) as ``uint8 H x W x 3`` RGB, decoded as
    the command line decodes it (a truncated file raises :class:`Error`)."""
    data, h, w = _native.read_image(os.fspath(path))
    return np.frombuffer(data, dtype=np.uint8).reshape(h, w, 3).copy()


def _images(images: Any, name: str, ndims: Tuple[int, ...] = (3, 4)) -> Tuple[bytes, str, Tuple[int, ...]]:
    """``images`` as (bytes, kind, shape without the channel axis), checked."""
    a = np.asarray(images)
    if a.ndim not in ndims or a.shape[-1] != 3:
        want = " or ".join({3: "H x W x 3", 4: "N x H x W x 3", 5: "B x N x H x W x 3"}[n] for n in ndims)
        raise ValueError(f"{name}: expected {want} RGB, found shape {a.shape}")
    if 0 in a.shape:
        raise ValueError(f"{name}: empty array of shape {a.shape}")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a).tobytes(), "u8", a.shape[:-1]
    if a.dtype.kind == "f":
        f = np.ascontiguousarray(a, dtype=np.float32)
        if not np.isfinite(f).all():
            raise ValueError(f"{name}: float images must be finite")
        lo, hi = float(f.min()), float(f.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"{name}: float images must hold values in [0, 1], found {lo:g} to {hi:g} "
                "(divide 0-255 values by 255, or pass them as uint8)"
            )
        return f.tobytes(), "f32", a.shape[:-1]
    raise TypeError(f"{name}: expected uint8 (0-255) or float (0-1) values, found dtype {a.dtype}")


def _depth(depth: Any, name: str) -> np.ndarray:
    """``depth`` as a float32 ``N x H x W`` stack (an ``H x W`` map becomes one)."""
    a = np.asarray(depth)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a numeric depth map in metres, found dtype {a.dtype}")
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or 0 in a.shape:
        raise ValueError(f"{name}: expected an H x W map or an N x H x W stack, found shape {np.shape(depth)}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _intrinsics(intrinsics: Intrinsics) -> Tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from a 4-sequence or a 3x3 matrix, checked."""
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape == (3, 3):
        k = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    if k.shape != (4,):
        raise ValueError(f"intrinsics: expected (fx, fy, cx, cy) or a 3x3 matrix, found shape {k.shape}")
    if not (np.isfinite(k).all() and k[0] > 0 and k[1] > 0):
        raise ValueError(f"intrinsics: expected finite values with fx, fy > 0, found {tuple(k)}")
    return (float(k[0]), float(k[1]), float(k[2]), float(k[3]))


def _poses(poses: Any, name: str) -> np.ndarray:
    a = np.asarray(poses)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected N x 4 x 4 poses, found shape {a.shape}")
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected numeric poses, found dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float64)


class Model:
    """A trained checkpoint (DepthNet and PoseNet) ready for inference.

    Load one with :meth:`Model.load`. Its networks take images of
    :attr:`height` x :attr:`width` pixels; images of other sizes are resized to it
    (area average) and the depth resized back, as ``indoor-geonet predict`` does.
    """

    def __init__(self, native: "_native.NativeModel") -> None:
        self._native = native
        self._meta: Dict[str, Any] = _object(native.meta_json)

    @classmethod
    def load(cls, path: PathLike, device: str = "cpu", precision: str = "f32") -> "Model":
        """Loads the checkpoint at ``path`` (``.safetensors`` written by ``train``).

        ``device``: ``cpu``, ``wgpu``, ``wgpu:N`` or ``cuda:N`` (GPU backends need a
        package built with their feature). ``precision``: ``f32`` or ``bf16``.
        """
        return cls(_native.NativeModel.load(os.fspath(path), device, precision))

    @property
    def meta(self) -> Dict[str, Any]:
        """The checkpoint's metadata: ``model`` (``depth`` with the encoder, ``height``,
        ``width``, ``snippet_len``, ...), ``training_mode`` and ``step``."""
        return _object(json.dumps(self._meta))

    @property
    def height(self) -> int:
        """The networks' input height, pixels."""
        return int(self._meta["model"]["height"])

    @property
    def width(self) -> int:
        """The networks' input width, pixels."""
        return int(self._meta["model"]["width"])

    @property
    def snippet_len(self) -> int:
        """Frames per snippet that PoseNet reads (the reference is the middle one)."""
        return int(self._meta["model"]["snippet_len"])

    @property
    def device(self) -> str:
        """The device the model runs on, in words."""
        return self._native.device_name

    def __repr__(self) -> str:
        m = self._meta["model"]
        return (
            f"Model(encoder={m.get('depth', {}).get('encoder')!r}, size={self.height}x{self.width}, snippet_len={self.snippet_len}, "
            f"training_mode={self._meta.get('training_mode')!r}, step={self._meta.get('step')})"
        )

    def predict_depth(self, images: Any) -> np.ndarray:
        """DepthNet's metric depth of an image (``H x W x 3`` -> ``H x W``) or a batch
        (``N x H x W x 3`` -> ``N x H x W``), ``float32`` metres at the images' size.

        Equal, bit for bit, to the ``.npy`` that ``indoor-geonet predict`` writes for
        the same checkpoint and image file.
        """
        data, kind, shape = _images(images, "images")
        single = len(shape) == 2
        shape3 = (1, *shape) if single else shape
        out = np.frombuffer(self._native.predict_depth(data, kind, list(shape3)), dtype=np.float32).reshape(shape3)
        return out[0].copy() if single else out.copy()

    def predict_poses(self, frames: Any) -> np.ndarray:
        """PoseNet's relative poses of a snippet: ``frames`` are its :attr:`snippet_len`
        images in time order (``N x H x W x 3``; a batch of snippets ``B x N x H x W x 3``).

        Returns the ``src_from_ref`` 4x4 matrices of every neighbour, reference (the
        middle frame) left out: ``(N-1) x 4 x 4`` (``B x (N-1) x 4 x 4``), ``float64``,
        translation in the model's units (metres for a weakly supervised model).
        """
        data, kind, shape = _images(frames, "frames", (4, 5))
        single = len(shape) == 3
        shape4 = (1, *shape) if single else shape
        b, n = shape4[0], shape4[1]
        raw = self._native.predict_poses(data, kind, list(shape4))
        out = np.frombuffer(raw, dtype=np.float64).reshape(b, n - 1, 4, 4)
        return out[0].copy() if single else out.copy()

    def point_cloud(
        self, image: Any, depth: Optional[Any] = None, intrinsics: Optional[Intrinsics] = None, max_depth: float = 10.0
    ) -> Tuple[np.ndarray, np.ndarray]:
        """The coloured point cloud of ``image``: its depth (predicted where ``depth`` is
        None) back-projected through ``intrinsics`` (None: a 60-degree horizontal field
        of view, as ``predict`` assumes). See :func:`point_cloud`."""
        if depth is None:
            depth = self.predict_depth(image)
        if intrinsics is None:
            h, w = np.shape(image)[:2]
            intrinsics = _native.assumed_intrinsics(w, h)
        return point_cloud(image, depth, intrinsics, max_depth)


def point_cloud(image: Any, depth: Any, intrinsics: Intrinsics, max_depth: float = 10.0) -> Tuple[np.ndarray, np.ndarray]:
    """Back-projects every pixel of ``depth`` (``H x W`` metres) with a depth in
    (0, ``max_depth``] through ``intrinsics``, coloured by ``image`` (``H x W x 3``).

    Returns ``(points, colours)``: ``float32 M x 3`` in the camera frame (x right, y
    down, z forward, metres) and ``uint8 M x 3``, row by row: the points of
    ``predict --outputs ply``.
    """
    data, kind, shape = _images(image, "image", (3,))
    d = _depth(depth, "depth")
    if d.shape[0] != 1 or d.shape[1:] != tuple(shape):
        raise ValueError(f"depth: expected one {shape[0]} x {shape[1]} map (the image's size), found shape {np.shape(depth)}")
    h, w = shape
    points, colours = _native.point_cloud(data, kind, h, w, d.tobytes(), _intrinsics(intrinsics), float(max_depth))
    return (np.frombuffer(points, dtype=np.float32).reshape(-1, 3).copy(), np.frombuffer(colours, dtype=np.uint8).reshape(-1, 3).copy())


def odometry(model: Model, frames: Any, intrinsics: Optional[Intrinsics] = None, stride: int = 1) -> np.ndarray:
    """Visual odometry over a frame sequence (``N x H x W x 3``, time order), as
    ``indoor-geonet odometry`` runs it on a recording: every ``stride``-th frame,
    cut into the model's snippets, PoseNet's motion between consecutive centres chained.

    Returns camera-to-world poses (``M x 4 x 4`` ``float64``, the first pose the
    identity) of the thinned frames ``r, r+1, ...`` (``r = snippet_len // 2``), i.e. of
    ``frames[r*stride], frames[(r+1)*stride], ...``; model units (metres for a weakly
    supervised model). ``intrinsics`` are checked when given; PoseNet does not read them
    (as ``odometry --intrinsics``).
    """
    if not isinstance(model, Model):
        raise TypeError(f"model: expected an indoor_geonet.Model, found {type(model).__name__}")
    if intrinsics is not None:
        _intrinsics(intrinsics)
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride: expected a whole number of frames >= 1, found {stride!r}")
    data, kind, shape = _images(frames, "frames", (4,))
    raw = model._native.odometry(data, kind, list(shape), int(stride))
    return np.frombuffer(raw, dtype=np.float64).reshape(-1, 4, 4).copy()


def evaluate_depth(
    pred: Any,
    gt: Any,
    median_scaling: bool = False,
    min_depth: float = 0.1,
    max_depth: float = 10.0,
    crop: str = "none",
) -> Dict[str, Any]:
    """Eigen et al.'s depth metrics, per image then averaged: ``pred`` and ``gt`` are
    ``H x W`` maps or ``N x H x W`` stacks in metres (predictions of another size are
    resized to the ground truth's). Ground truth in (``min_depth``, ``max_depth``) counts;
    ``median_scaling`` multiplies each prediction by median(gt) / median(pred).

    Returns what ``eval depth --json`` prints: ``{"metrics": {"abs_rel", "sq_rel",
    "rmse", "rmse_log", "a1", "a2", "a3"}, "count": images scored, "skipped": [...]}``.
    """
    p, g = _depth(pred, "pred"), _depth(gt, "gt")
    if p.shape[0] != g.shape[0]:
        raise ValueError(f"pred: {p.shape[0]} predictions for {g.shape[0]} ground-truth maps")
    text = _native.evaluate_depth(
        p.tobytes(), list(p.shape), g.tobytes(), list(g.shape), bool(median_scaling), float(min_depth), float(max_depth), crop
    )
    return _object(text)


def evaluate_trajectory(
    pred: Union[Any, PathLike], gt: Union[Any, PathLike], alignment: str = "sim3", delta: int = 1
) -> Dict[str, Any]:
    """Full-trajectory ATE (after Umeyama alignment) and RPE over ``delta`` frames.

    ``pred`` and ``gt``: camera-to-world poses already paired (``N x 4 x 4`` arrays),
    or two TUM trajectory files (paired by timestamp within 20 ms). ``alignment``:
    ``sim3`` (a scale too, for self-supervised models) or ``se3`` (metric ones).
    Returns what ``eval trajectory --json`` prints.
    """
    if alignment not in ("sim3", "se3"):
        raise ValueError(f"alignment: expected 'sim3' or 'se3', found {alignment!r}")
    with_scale = alignment == "sim3"
    if isinstance(pred, (str, os.PathLike)) and isinstance(gt, (str, os.PathLike)):
        return _object(_native.evaluate_trajectory_files(os.fspath(pred), os.fspath(gt), with_scale, int(delta)))
    if isinstance(pred, (str, os.PathLike)) or isinstance(gt, (str, os.PathLike)):
        raise TypeError("pred, gt: give two TUM files or two arrays of poses, not one of each")
    p, g = _poses(pred, "pred"), _poses(gt, "gt")
    return _object(_native.evaluate_trajectory(p.tobytes(), g.tobytes(), with_scale, int(delta)))


def _argv(options: Mapping[str, Any]) -> List[str]:
    """Keyword options as the command line's: ``snippet_len=3`` -> ``--snippet-len 3``,
    ``True`` -> the bare flag, ``False`` / ``None`` left out, a list -> the flag once
    per item."""
    argv: List[str] = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            argv.append(flag)
        elif isinstance(value, (list, tuple)):
            for item in value:
                argv += [flag, os.fspath(item) if isinstance(item, os.PathLike) else str(item)]
        else:
            argv += [flag, os.fspath(value) if isinstance(value, os.PathLike) else str(value)]
    return argv


def _paths(value: Union[PathLike, Iterable[PathLike]]) -> List[str]:
    if isinstance(value, (str, os.PathLike)):
        return [os.fspath(value)]
    return [os.fspath(v) for v in value]


def prepare(input: Union[PathLike, Iterable[PathLike]], out: PathLike, **options: Any) -> Optional[Dict[str, Any]]:
    """Cuts recordings into training snippets: ``indoor-geonet prepare --input ...
    --out OUT`` with ``options`` as its other options (``snippet_len=3``,
    ``stride=9``, ``height=48``, ``width=64``, ``frames="0:300"``, ``format="7scenes"``,
    ...; ``indoor-geonet prepare --help`` lists them). Resumable; Ctrl-C stops after
    the snippet being written.

    Returns the summary (snippets written, found complete, dropped; train and val
    counts; warnings), or None for ``verify=True``.
    """
    argv = _argv({"input": _paths(input), "out": out, **options})
    return cast(Optional[Dict[str, Any]], json.loads(_native.prepare(argv)))


def train(
    config: Union[Mapping[str, Any], PathLike, None] = None,
    *,
    overrides: Sequence[str] = (),
    resume: bool = False,
    quiet: bool = False,
) -> Dict[str, Any]:
    """Trains DepthNet and PoseNet as ``indoor-geonet train`` does.

    ``config``: a TOML file, or a dict with the file's layout (``{"data": ...,
    "out_dir": ..., "mode": "wsup", "max_steps": 100, "optim": {"lr": 1e-3}}``;
    ``indoor-geonet train --print-config`` shows every field; an entry that is None
    takes its default), or None for the defaults. ``overrides``: ``key=value`` strings applied after it, as ``--set``.
    ``resume``: continue from the newest checkpoint in ``out_dir/checkpoints``.
    Progress goes to standard error unless ``quiet``. Ctrl-C stops after the step in
    progress with a checkpoint written (``resume=True`` goes on) and raises
    ``KeyboardInterrupt``.

    Returns ``{"steps", "model", "best", "last_validation"}``: steps taken, the final
    model's path, the best model's by validation (or None) and the last validation's
    scores (or None).
    """
    overrides = [str(o) for o in overrides]
    if config is None:
        text = _native.train(None, None, overrides, bool(resume), not quiet)
    elif isinstance(config, (str, os.PathLike)):
        text = _native.train(os.fspath(config), None, overrides, bool(resume), not quiet)
    elif isinstance(config, Mapping):
        table = json.dumps(_without_none(config), default=os.fspath)
        text = _native.train(None, table, overrides, bool(resume), not quiet)
    else:
        raise TypeError(f"config: expected a dict, a TOML file's path or None, found {type(config).__name__}")
    return _object(text)


def _without_none(value: Any) -> Any:
    """``value`` with the dict entries that are None left out (TOML has no null: a field
    left out takes its default)."""
    if isinstance(value, Mapping):
        return {str(k): _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_without_none(v) for v in value]
    return value


def experiment(
    train: Union[PathLike, Iterable[PathLike]], test: Union[PathLike, Iterable[PathLike]], out: PathLike, **options: Any
) -> Dict[str, Any]:
    """The recommended CPU recipe on recordings: ``indoor-geonet experiment --train ...
    --test ... --out OUT`` with ``options`` as its other options (``train_frames="0:450"``,
    ``test_frames="450:600"``, ``seeds=3``, ``unsup_steps=...``, ``set=["key=value"]``,
    ``quiet=True``, ...). Prints its progress and tables as the CLI does; Ctrl-C stops
    the run in progress after its current step (checkpoint written).

    Returns the ``metrics.json`` it wrote into ``out`` (every model's scores beside the
    constant and mean-depth-map baselines, per seed, and the findings).
    """
    argv = _argv({"train": _paths(train), "test": _paths(test), "out": out, **options})
    return _object(_native.experiment(argv))
