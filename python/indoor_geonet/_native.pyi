"""Type stub of indoor_geonet._native, the Rust extension module (python/src).

Arrays cross as C-ordered ``bytes`` with their shape; the package around it
(``indoor_geonet``) checks and converts numpy arrays. Image ``kind`` is ``"u8"``
(values 0-255) or ``"f32"`` (values 0-1).
"""

from typing import List, Optional, Sequence, Tuple

class IndoorGeonetError(RuntimeError):
    """An error of the library: a file's content, a diverged run, an internal error."""

class NativeModel:
    """A checkpoint's networks ready for inference on one device."""

    @staticmethod
    def load(path: str, device: str, precision: str) -> "NativeModel": ...
    @property
    def meta_json(self) -> str: ...
    @property
    def device_name(self) -> str: ...
    def predict_depth(self, data: bytes, kind: str, shape: Sequence[int]) -> bytes:
        """float32 [count, height, width] metres of images [count, height, width, 3]."""
    def predict_poses(self, data: bytes, kind: str, shape: Sequence[int]) -> bytes:
        """float64 [batch, N-1, 4, 4] src_from_ref of snippets [batch, N, height, width, 3]."""
    def odometry(self, data: bytes, kind: str, shape: Sequence[int], stride: int) -> bytes:
        """float64 [M, 4, 4] camera-to-world poses."""

def version() -> str: ...
def read_image(path: str) -> Tuple[bytes, int, int]: ...
def point_cloud(
    image: bytes, kind: str, height: int, width: int, depth: bytes, intrinsics: Tuple[float, float, float, float], max_depth: float
) -> Tuple[bytes, bytes]: ...
def assumed_intrinsics(width: int, height: int) -> Tuple[float, float, float, float]: ...
def evaluate_depth(
    pred: bytes,
    pred_shape: Sequence[int],
    gt: bytes,
    gt_shape: Sequence[int],
    median_scaling: bool,
    min_depth: float,
    max_depth: float,
    crop: str,
) -> str: ...
def evaluate_trajectory(pred: bytes, gt: bytes, with_scale: bool, delta: int) -> str: ...
def evaluate_trajectory_files(pred: str, gt: str, with_scale: bool, delta: int) -> str: ...
def prepare(argv: List[str]) -> str: ...
def train(config_path: Optional[str], config_json: Optional[str], overrides: List[str], resume: bool, progress: bool) -> str: ...
def experiment(argv: List[str]) -> str: ...
