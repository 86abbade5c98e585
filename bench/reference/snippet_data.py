"""PyTorch/NumPy reference of indoor-geonet's snippet loader (src/data/loader.rs,
src/data/snippet.rs, src/data/resize.rs, src/data/rng.rs).

A prepared dataset holds `<split>.txt` (`<seq> <id>` lines), `<seq>/<id>.png` (the N frames
side by side), `<seq>/<id>_cam.txt` (K), optionally `<seq>/<id>_depth.png` (16-bit) and
`<seq>/<id>_pose.txt`, and `snippets.json`. Batches are drawn as the Rust loader draws them:
SplitMix64 shuffles per (seed, epoch), one random scale + crop per batch, gamma /
brightness / colour per sample (GeoNet's augmentation), area resizing with the same
pixel-footprint weights, frames mapped to [-1, 1].
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

MASK64 = (1 << 64) - 1


class SplitMix64:
    """rng.rs SplitMix64, bit for bit."""

    def __init__(self, seed: int):
        self.state = seed & MASK64

    @classmethod
    def derive(cls, seed: int, keys):
        r = cls(seed ^ 0x5851F42D4C957F2D)
        for k in keys:
            h = r.next_u64() ^ ((k * 0x9E3779B97F4A7C15) & MASK64)
            r = cls(h)
        return r

    def next_u64(self) -> int:
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
        return z ^ (z >> 31)

    def next_f64(self) -> float:
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self.next_f64()

    def below(self, n: int) -> int:
        return (self.next_u64() * n) >> 64

    def shuffle(self, items: list):
        for i in range(len(items) - 1, 0, -1):
            j = self.below(i + 1)
            items[i], items[j] = items[j], items[i]


@lru_cache(maxsize=64)
def axis_matrix(n_in: int, n_out: int) -> np.ndarray:
    """resize.rs axis_weights as a dense [n_out, n_in] float32 matrix: area averaging when
    shrinking, linear interpolation between the two nearest centres when enlarging."""
    scale = n_in / n_out
    m = np.zeros((n_out, n_in), dtype=np.float32)
    for o in range(n_out):
        if scale > 1.0:
            lo, hi = o * scale, (o + 1) * scale
            k = int(np.floor(lo))
            while k < hi and k < n_in:
                overlap = max(min(hi, k + 1) - max(lo, k), 0.0)
                if overlap > 1e-9:
                    m[o, k] = np.float32(overlap / scale)
                k += 1
        else:
            x = min(max((o + 0.5) * scale - 0.5, 0.0), n_in - 1)
            k0 = int(np.floor(x))
            f = x - k0
            if k0 + 1 < n_in and f > 1e-9:
                m[o, k0] = np.float32(1.0 - f)
                m[o, k0 + 1] = np.float32(f)
            else:
                m[o, k0] = 1.0
    return m


def resize_area(planes: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """resize_rgb_area on [..., H, W] float32 planes."""
    h, w = planes.shape[-2:]
    if (h, w) == (out_h, out_w):
        return planes
    return axis_matrix(h, out_h) @ planes @ axis_matrix(w, out_w).T


def resize_depth_valid_mean(depth: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """resize.rs resize_depth_valid_mean on [..., H, W]: weighted mean of the valid depths."""
    h, w = depth.shape[-2:]
    valid = (np.isfinite(depth) & (depth > 0)).astype(np.float32)
    clean = np.where(valid > 0, depth, 0.0).astype(np.float32)
    rows, cols = axis_matrix(h, out_h), axis_matrix(w, out_w)
    s = rows @ clean @ cols.T
    c = rows @ valid @ cols.T
    return np.where(c > 0, s / np.maximum(c, 1e-30), 0.0).astype(np.float32)


@dataclass
class Augmentation:
    """loader.rs Augmentation::default (GeoNet)."""
    max_scale: float = 1.15
    colour_prob: float = 0.5
    gamma: tuple = (0.8, 1.2)
    brightness: tuple = (0.5, 2.0)
    colour: tuple = (0.8, 1.2)


def read_numbers(path: str):
    text = open(path).read().replace(",", " ")
    return [float(v) for v in text.split()]


class SnippetDataset:
    """snippet.rs SnippetDataset: one split of a prepared dataset."""

    def __init__(self, root: str, split: str = "train", snippet_len=None):
        self.root = root
        meta_path = os.path.join(root, "snippets.json")
        self.meta = json.load(open(meta_path)) if os.path.exists(meta_path) else None
        self.snippet_len = snippet_len or (self.meta or {}).get("snippet_len")
        if not self.snippet_len:
            raise ValueError(f"{root}: no snippets.json: give the snippet length")
        self.entries = []
        for line in open(os.path.join(root, f"{split}.txt")):
            parts = line.split()
            if parts:
                self.entries.append((parts[0], parts[1]))
        if not self.entries:
            raise ValueError(f"{root}/{split}.txt lists no snippets")

    def __len__(self):
        return len(self.entries)

    def load(self, index: int):
        """[N, 3, H, W] float32 in [0, 1], (fx, fy, cx, cy), depth [N, H, W] or None, poses."""
        from PIL import Image
        seq, sid = self.entries[index]
        base = os.path.join(self.root, seq, sid)
        n = self.snippet_len
        strip = np.asarray(Image.open(base + ".png").convert("RGB"), dtype=np.float32) / 255.0  # [H, N*W, 3]
        h, nw, _ = strip.shape
        if nw % n:
            raise ValueError(f"{base}.png: strip width {nw} is not a multiple of {n}")
        w = nw // n
        frames = np.ascontiguousarray(strip.reshape(h, n, w, 3).transpose(1, 3, 0, 2))
        k = read_numbers(base + "_cam.txt")
        k = (k[0], k[1], k[2], k[3]) if len(k) == 4 else (k[0], k[4], k[2], k[5])
        depth = None
        if os.path.isfile(base + "_depth.png"):
            units = (self.meta or {}).get("depth_units_per_m", 1000.0)
            d = np.asarray(Image.open(base + "_depth.png"), dtype=np.float32) / np.float32(units)
            depth = np.ascontiguousarray(d.reshape(h, n, w).transpose(1, 0, 2))
        poses = None
        if os.path.isfile(base + "_pose.txt"):
            poses = [[float(v) for v in line.split()] for line in open(base + "_pose.txt") if line.strip()]
        return frames, k, depth, poses


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool = True):
    order = list(range(n))
    if shuffle:
        SplitMix64.derive(seed, [epoch]).shuffle(order)
    return order


def resized_k(k, sx, sy):
    fx, fy, cx, cy = k
    return (fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5)


def prepare_sample(frames, k, depth, aug: Augmentation | None, scale_crop, rng: SplitMix64, resize_to=None):
    """loader.rs prepare_sample: optional resize, random scale + crop, colour changes, [-1, 1]."""
    n, _, h, w = frames.shape
    if resize_to is not None and tuple(resize_to) != (h, w):
        th, tw = resize_to
        k = resized_k(k, tw / w, th / h)
        frames = resize_area(frames, th, tw)
        depth = None if depth is None else resize_depth_valid_mean(depth, th, tw)
        h, w = th, tw
    if aug is not None:
        sx, sy, ux, uy = scale_crop
        w1, h1 = max(int(w * sx), w), max(int(h * sy), h)
        x0 = min(int(ux * (w1 - w + 1)), w1 - w)
        y0 = min(int(uy * (h1 - h + 1)), h1 - h)
        if (w1, h1) != (w, h):
            frames = resize_area(frames, h1, w1)[..., y0:y0 + h, x0:x0 + w]
            if depth is not None:
                depth = resize_depth_valid_mean(depth, h1, w1)[..., y0:y0 + h, x0:x0 + w]
            fx, fy, cx, cy = resized_k(k, w1 / w, h1 / h)
            k = (fx, fy, cx - x0, cy - y0)
        if rng.next_f64() < aug.colour_prob:
            gamma = np.float32(rng.uniform(*aug.gamma))
            brightness = np.float32(rng.uniform(*aug.brightness))
            colour = np.array([rng.uniform(*aug.colour) for _ in range(3)], dtype=np.float32)
            lut = 1024
            table = (np.arange(lut + 1, dtype=np.float32) / np.float32(lut)) ** gamma
            x = np.clip(frames, 0.0, 1.0) * np.float32(lut)
            ki = np.minimum(x.astype(np.int64), lut - 1)
            g = table[ki] + (table[ki + 1] - table[ki]) * (x - ki.astype(np.float32))
            gain = (brightness * colour).reshape(1, 3, 1, 1)
            frames = np.clip(g * gain, 0.0, 1.0)
    frames = np.ascontiguousarray(frames, dtype=np.float32) * 2.0 - 1.0
    return frames, k, depth


class BatchDataset:
    """Batch `i` of an epoch, built as loader.rs build_batch builds it (the torch
    DataLoader's workers each build whole batches, like one rayon-parallel build_batch)."""

    def __init__(self, dataset: SnippetDataset, batch_size: int = 4, seed: int = 0, epoch: int = 0,
                 augment: Augmentation | None = None, shuffle: bool = True, resize_to=None, drop_last: bool = True):
        self.dataset, self.batch_size, self.seed, self.augment, self.resize_to = dataset, batch_size, seed, augment, resize_to
        self.set_epoch(epoch, shuffle, drop_last)

    def set_epoch(self, epoch: int, shuffle: bool = True, drop_last: bool = True):
        self.epoch = epoch
        self.order = epoch_order(len(self.dataset), self.seed, epoch, shuffle)
        n, b = len(self.dataset), self.batch_size
        self.n_batches = n // b if drop_last else -(-n // b)

    def __len__(self):
        return self.n_batches

    def __getitem__(self, key):
        """Batch `key` of the current epoch, or `key = (epoch, index)` (for persistent
        DataLoader workers, whose copy of the dataset does not see set_epoch)."""
        import torch
        if isinstance(key, (tuple, list)):
            epoch, index = key
            if epoch != self.epoch:
                self.set_epoch(epoch)
        else:
            index = key
        b = self.batch_size
        indices = self.order[index * b:(index + 1) * b]
        rng_b = SplitMix64.derive(self.seed, [self.epoch, indices[0] if indices else 0, 2])
        scale_crop = None
        if self.augment is not None:
            m = max(self.augment.max_scale, 1.0)
            scale_crop = [rng_b.uniform(1.0, m), rng_b.uniform(1.0, m), rng_b.next_f64(), rng_b.next_f64()]
        frames, ks, depths, ids = [], [], [], []
        for i in indices:
            f, k, d, _poses = self.dataset.load(i)
            rng = SplitMix64.derive(self.seed, [self.epoch, i, 1])
            f, k, d = prepare_sample(f, k, d, self.augment, scale_crop, rng, self.resize_to)
            frames.append(f)
            ks.append([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]])
            depths.append(d)
            ids.append(self.dataset.entries[i])
        out = {
            "frames": torch.from_numpy(np.stack(frames)),  # [B, N, 3, H, W] in [-1, 1]
            "intrinsics": torch.tensor(ks, dtype=torch.float32),  # [B, 3, 3]
            "ids": ids,
        }
        if any(d is not None for d in depths):
            n, _, h, w = frames[0].shape
            out["depth_m"] = torch.from_numpy(np.stack([d if d is not None else np.zeros((n, h, w), np.float32) for d in depths]))
        return out


class EpochSampler:
    """Yields `(epoch, batch index)` for the first `batches` batches of epoch `epoch` (set
    it before each pass); lives in the main process, so it works with persistent workers."""

    def __init__(self, batches: int):
        self.batches, self.epoch = batches, 0

    def __iter__(self):
        return iter([(self.epoch, i) for i in range(self.batches)])

    def __len__(self):
        return self.batches


def make_loader(root: str, batch_size: int = 4, workers: int = 2, augment: bool = True, seed: int = 0,
                split: str = "train", prefetch: int = 4, resize_to=None, batches: int | None = None):
    """A torch DataLoader over the first `batches` batches (default all) of an epoch, built
    by `workers` persistent worker processes, `prefetch` batches in flight (the Rust
    loader's default: 4). Set `sampler.epoch` before each pass. Returns (loader, dataset, sampler)."""
    import torch
    ds = BatchDataset(SnippetDataset(root, split), batch_size, seed, 0, Augmentation() if augment else None, True, resize_to)
    sampler = EpochSampler(len(ds) if batches is None else min(batches, len(ds)))
    kwargs = dict(batch_size=None, sampler=sampler, num_workers=workers)
    if workers > 0:
        kwargs.update(prefetch_factor=max(1, prefetch // workers), persistent_workers=True)
    return torch.utils.data.DataLoader(ds, **kwargs), ds, sampler
