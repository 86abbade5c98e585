"""PyTorch reference of indoor-geonet's networks, geometry and losses.

A line-by-line port of the Rust crate (src/model, src/geometry, src/loss, src/train/step.rs
and src/train/mod.rs::optimisation_step), written to time the same work in PyTorch and to
check that both compute the same thing (check_equal.py). Module names follow the Rust
parameter paths, so an indoor-geonet checkpoint loads with `load_checkpoint` (burn's
batch-norm `gamma`/`beta` become `weight`/`bias`).

Encoders: the torchvision-layout ResNets and EfficientNet-Lite0 (src/model/efficientnet.rs,
its stage table taken from efficientnet_lite0.py, the ImageNet known-answer reference), the
latter also as PoseNet's stacked-snippet encoder (pose_net.rs LitePose).

Conventions (as in src/geometry/mod.rs): pixel (row i, col j) has its centre at x = j, y = i;
pose vectors [tx, ty, tz, rx, ry, rz] describe src_from_ref with R = Rx Ry Rz; depth is
camera z in metres and disp = 1/depth; images are in [-1, 1].
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

# Lite0's stages and its block sequence: the same as the ImageNet known-answer reference's.
from efficientnet_lite0 import EPS as LITE_BN_EPSILON, blocks as lite0_blocks, same_padding

# ----------------------------------------------------------------------------------------
# Networks (src/model)
# ----------------------------------------------------------------------------------------

# src/model/resnet.rs EncoderKind::spec: (bottleneck, blocks, stem, widths)
ENCODER_SPECS = {
    "resnet50": (True, (3, 4, 6, 3), 64, (64, 128, 256, 512)),
    "resnet34": (False, (3, 4, 6, 3), 64, (64, 128, 256, 512)),
    "resnet18": (False, (2, 2, 2, 2), 64, (64, 128, 256, 512)),
    "tiny": (False, (1, 1, 1, 1), 16, (16, 32, 64, 128)),
}

# src/model/depth_net.rs DepthNetConfig::new
DECODER_WIDTHS = {"tiny": (64, 32, 16, 16, 8)}
DEFAULT_DECODER_WIDTHS = (256, 128, 64, 32, 16)

# src/model/pose_net.rs
POSE_CHANNELS = (16, 32, 64, 128, 256, 256, 256)
POSE_KERNELS = (7, 5, 3, 3, 3, 3, 3)
POSE_OUTPUT_SCALE = 0.01

# src/model/efficientnet.rs
LITE0 = "efficientnet-lite0"
LITE0_STEM = 32
LITE0_TAPS = (0, 2, 4, 10, 15)
LITE0_FEATURES = (16, 24, 40, 112, 320)
LITE_BN_MOMENTUM = 0.01
LITE_POSE_WIDTH = 256  # pose_net.rs: Monodepth2's pose decoder

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def conv(cin: int, cout: int, kernel: int, stride: int, bias: bool) -> nn.Conv2d:
    """layers.rs `conv`: k x k, stride, zero padding k // 2 on every side."""
    return nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=bias)


def batch_norm(c: int) -> nn.BatchNorm2d:
    """layers.rs `batch_norm`: epsilon 1e-5, momentum 0.1 (burn's and PyTorch's defaults)."""
    return nn.BatchNorm2d(c, eps=1e-5, momentum=0.1)


def _fold(conv_: nn.Conv2d, bn: nn.Module) -> nn.Conv2d:
    if isinstance(bn, nn.BatchNorm2d):
        return torch.nn.utils.fusion.fuse_conv_bn_eval(conv_, bn)
    return conv_


class ConvBnRelu(nn.Module):
    """layers.rs ConvBnRelu: conv (no bias) + BN + ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int):
        super().__init__()
        self.conv = conv(cin, cout, kernel, stride, False)
        self.bn = batch_norm(cout)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))

    def fold_(self):
        self.conv, self.bn = _fold(self.conv, self.bn), nn.Identity()


class Downsample(nn.Module):
    """resnet.rs Downsample: 1x1 conv with stride + BN (torchvision downsample.0/.1)."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv = conv(cin, cout, 1, stride, False)
        self.bn = batch_norm(cout)

    def forward(self, x):
        return self.bn(self.conv(x))

    def fold_(self):
        self.conv, self.bn = _fold(self.conv, self.bn), nn.Identity()


class BasicBlock(nn.Module):
    def __init__(self, cin: int, width: int, stride: int):
        super().__init__()
        self.conv1 = conv(cin, width, 3, stride, False)
        self.bn1 = batch_norm(width)
        self.conv2 = conv(width, width, 3, 1, False)
        self.bn2 = batch_norm(width)
        self.downsample = Downsample(cin, width, stride) if (stride != 1 or cin != width) else None

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        s = self.downsample(x) if self.downsample is not None else x
        return F.relu(y + s)

    def fold_(self):
        self.conv1, self.bn1 = _fold(self.conv1, self.bn1), nn.Identity()
        self.conv2, self.bn2 = _fold(self.conv2, self.bn2), nn.Identity()
        if self.downsample is not None:
            self.downsample.fold_()


class Bottleneck(nn.Module):
    """torchvision Bottleneck v1.5 (stride on the 3x3)."""

    def __init__(self, cin: int, width: int, stride: int):
        super().__init__()
        out = width * 4
        self.conv1 = conv(cin, width, 1, 1, False)
        self.bn1 = batch_norm(width)
        self.conv2 = conv(width, width, 3, stride, False)
        self.bn2 = batch_norm(width)
        self.conv3 = conv(width, out, 1, 1, False)
        self.bn3 = batch_norm(out)
        self.downsample = Downsample(cin, out, stride) if (stride != 1 or cin != out) else None

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        s = self.downsample(x) if self.downsample is not None else x
        return F.relu(y + s)

    def fold_(self):
        self.conv1, self.bn1 = _fold(self.conv1, self.bn1), nn.Identity()
        self.conv2, self.bn2 = _fold(self.conv2, self.bn2), nn.Identity()
        self.conv3, self.bn3 = _fold(self.conv3, self.bn3), nn.Identity()
        if self.downsample is not None:
            self.downsample.fold_()


def feature_channels(encoder: str):
    if encoder == LITE0:
        return LITE0_FEATURES
    bottleneck, _, stem, widths = ENCODER_SPECS[encoder]
    e = 4 if bottleneck else 1
    return (stem, widths[0] * e, widths[1] * e, widths[2] * e, widths[3] * e)


class ResNetEncoder(nn.Module):
    """resnet.rs ResNetEncoder: 7x7/2 conv + BN + ReLU, 3x3/2 max-pool (padding 1), four
    stages; returns x0 (H/2) .. x4 (H/32)."""

    def __init__(self, encoder: str):
        super().__init__()
        bottleneck, blocks, stem, widths = ENCODER_SPECS[encoder]
        self.conv1 = conv(3, stem, 7, 2, False)
        self.bn1 = batch_norm(stem)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        channels = stem
        expansion = 4 if bottleneck else 1
        for s in range(4):
            stage = []
            for b in range(blocks[s]):
                stride = (1 if s == 0 else 2) if b == 0 else 1
                block = Bottleneck(channels, widths[s], stride) if bottleneck else BasicBlock(channels, widths[s], stride)
                channels = widths[s] * expansion
                stage.append(block)
            setattr(self, f"layer{s + 1}", nn.Sequential(*stage))

    def forward(self, x):
        x0 = F.relu(self.bn1(self.conv1(x)))
        x1 = self.layer1(self.maxpool(x0))
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        return [x0, x1, x2, x3, x4]

    def fold_(self):
        self.conv1, self.bn1 = _fold(self.conv1, self.bn1), nn.Identity()
        for s in range(1, 5):
            for block in getattr(self, f"layer{s}"):
                block.fold_()


def lite_bn(c: int) -> nn.BatchNorm2d:
    """efficientnet.rs lite_bn: epsilon 1e-3, momentum 0.01 (TensorFlow's decay 0.99)."""
    return nn.BatchNorm2d(c, eps=LITE_BN_EPSILON, momentum=LITE_BN_MOMENTUM)


class LiteConv2d(nn.Conv2d):
    """efficientnet.rs lite_conv: no bias (one after folding); stride 2 pads TensorFlow's
    "same" (`padding="tf-same"`: the total that gives ceil(size / 2) outputs, the odd one
    after, so 3x3 on an even size pads only after) or k // 2 on every side
    (`"symmetric"`); stride 1 pads k // 2 either way."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int, groups: int = 1, padding: str = "tf-same"):
        assert padding in ("tf-same", "symmetric"), padding
        tf_same = stride > 1 and padding == "tf-same"
        super().__init__(cin, cout, kernel, stride=stride, padding=0 if tf_same else kernel // 2, groups=groups, bias=False)
        self.tf_same = tf_same

    def forward(self, x):
        if not self.tf_same:
            return super().forward(x)
        left, right, top, bottom = same_padding(x.shape[-2], x.shape[-1], self.kernel_size[0], self.stride[0])
        if left == right and top == bottom:  # an odd size: symmetric after all
            return F.conv2d(x, self.weight, self.bias, self.stride, (top, left), 1, self.groups)
        return F.conv2d(F.pad(x, (left, right, top, bottom)), self.weight, self.bias, self.stride, 0, 1, self.groups)


class MbConv(nn.Module):
    """efficientnet.rs MbConv: 1x1 expansion + BN + ReLU6 (absent at expansion 1), depthwise
    k x k (the stride) + BN + ReLU6, 1x1 projection + BN, identity shortcut at stride 1 and
    the same width; no squeeze-excitation."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int, expand: int, padding: str):
        super().__init__()
        mid = cin * expand
        self.expand_conv = LiteConv2d(cin, mid, 1, 1, 1, padding) if expand != 1 else None
        self.bn0 = lite_bn(mid) if expand != 1 else None
        self.depthwise_conv = LiteConv2d(mid, mid, kernel, stride, mid, padding)
        self.bn1 = lite_bn(mid)
        self.project_conv = LiteConv2d(mid, cout, 1, 1, 1, padding)
        self.bn2 = lite_bn(cout)
        self.skip = stride == 1 and cin == cout

    def forward(self, x):
        y = F.relu6(self.bn0(self.expand_conv(x))) if self.expand_conv is not None else x
        y = F.relu6(self.bn1(self.depthwise_conv(y)))
        y = self.bn2(self.project_conv(y))
        return y + x if self.skip else y

    def fold_(self):
        if self.expand_conv is not None:
            self.expand_conv, self.bn0 = _fold(self.expand_conv, self.bn0), nn.Identity()
        self.depthwise_conv, self.bn1 = _fold(self.depthwise_conv, self.bn1), nn.Identity()
        self.project_conv, self.bn2 = _fold(self.project_conv, self.bn2), nn.Identity()


class LiteEncoder(nn.Module):
    """efficientnet.rs LiteEncoder without the classifier: 3x3/2 stem + BN + ReLU6, the 16
    MBConv blocks; returns the features after blocks 0, 2, 4, 10, 15 (16/24/40/112/320
    channels at H/2 .. H/32, sizes rounded up)."""

    def __init__(self, channels_in: int = 3, padding: str = "tf-same"):
        super().__init__()
        self.conv_stem = LiteConv2d(channels_in, LITE0_STEM, 3, 2, 1, padding)
        self.bn0 = lite_bn(LITE0_STEM)
        self.blocks = nn.ModuleList(MbConv(cin, out, k, s, e, padding) for _, k, s, e, cin, out in lite0_blocks())

    def forward(self, x):
        x = F.relu6(self.bn0(self.conv_stem(x)))
        taps = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in LITE0_TAPS:
                taps.append(x)
        return taps

    def stacked_(self, frames: int):
        """LiteEncoder::stacked: the stem for `frames` images stacked on channels, its
        weights repeated `frames` times along the input channels and divided by `frames`."""
        old = self.conv_stem
        stem = LiteConv2d(old.in_channels * frames, LITE0_STEM, 3, 2, 1, "tf-same" if old.tf_same else "symmetric")
        with torch.no_grad():
            stem.weight.copy_(torch.cat([old.weight] * frames, 1) / frames)
        self.conv_stem = stem
        return self

    def stage_parameters(self, tap: int) -> int:
        """summary.rs encoder_stage_params: the blocks after the previous tap up to this one
        (and the stem for x0)."""
        first = 0 if tap == 0 else LITE0_TAPS[tap - 1] + 1
        n = sum(count_parameters(b) for b in self.blocks[first:LITE0_TAPS[tap] + 1])
        return n + (count_parameters(self.conv_stem) + count_parameters(self.bn0) if tap == 0 else 0)

    def fold_(self):
        self.conv_stem, self.bn0 = _fold(self.conv_stem, self.bn0), nn.Identity()
        for block in self.blocks:
            block.fold_()


def resize_nearest(x, size):
    """layers.rs resize_nearest: burn's nearest (source index floor(o * in / out)), the
    same as PyTorch's mode="nearest"; a no-op at the same size."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="nearest")


def upsample2x(x):
    return resize_nearest(x, (2 * x.shape[-2], 2 * x.shape[-1]))


class DepthNet(nn.Module):
    """depth_net.rs DepthNet: encoder + GeoNet decoder, disparities at 4 scales."""

    def __init__(self, encoder: str = "resnet50", decoder_widths=None, disp_scale: float = 5.0,
                 min_disp: float = 0.01, imagenet_input: bool = False, lite_padding: str = "tf-same"):
        super().__init__()
        f = feature_channels(encoder)
        w = tuple(decoder_widths) if decoder_widths is not None else DECODER_WIDTHS.get(encoder, DEFAULT_DECODER_WIDTHS)
        self.encoder = LiteEncoder(3, lite_padding) if encoder == LITE0 else ResNetEncoder(encoder)
        self.upconv5 = ConvBnRelu(f[4], w[0], 3, 1)
        self.iconv5 = ConvBnRelu(w[0] + f[3], w[0], 3, 1)
        self.upconv4 = ConvBnRelu(w[0], w[1], 3, 1)
        self.iconv4 = ConvBnRelu(w[1] + f[2], w[1], 3, 1)
        self.disp4 = conv(w[1], 1, 3, 1, True)
        self.upconv3 = ConvBnRelu(w[1], w[2], 3, 1)
        self.iconv3 = ConvBnRelu(w[2] + f[1] + 1, w[2], 3, 1)
        self.disp3 = conv(w[2], 1, 3, 1, True)
        self.upconv2 = ConvBnRelu(w[2], w[3], 3, 1)
        self.iconv2 = ConvBnRelu(w[3] + f[0] + 1, w[3], 3, 1)
        self.disp2 = conv(w[3], 1, 3, 1, True)
        self.upconv1 = ConvBnRelu(w[3], w[4], 3, 1)
        self.iconv1 = ConvBnRelu(w[4] + 1, w[4], 3, 1)
        self.disp1 = conv(w[4], 1, 3, 1, True)
        self.disp_scale = disp_scale
        self.min_disp = min_disp
        self.imagenet_input = imagenet_input

    def forward(self, images, trace=None):
        h, w = images.shape[-2:]
        if self.imagenet_input:
            mean = images.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
            std = images.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
            images = ((images + 1.0) * 0.5 - mean) / std
        x0, x1, x2, x3, x4 = self.encoder(images)
        t = trace or (lambda name, x: None)
        for name, x in zip(("encoder.x0", "encoder.x1", "encoder.x2", "encoder.x3", "encoder.x4"), (x0, x1, x2, x3, x4)):
            t(name, x)

        def up(unit, x, to):
            return resize_nearest(unit(upsample2x(x)), to)

        def head(c, x):
            return torch.sigmoid(c(x)) * self.disp_scale + self.min_disp

        def tr(name, x):
            t(name, x)
            return x

        size = lambda x: tuple(x.shape[-2:])
        u5 = tr("upconv5", up(self.upconv5, x4, size(x3)))
        i5 = tr("iconv5", self.iconv5(torch.cat([u5, x3], 1)))
        u4 = tr("upconv4", up(self.upconv4, i5, size(x2)))
        i4 = tr("iconv4", self.iconv4(torch.cat([u4, x2], 1)))
        d4 = tr("disp4", head(self.disp4, i4))
        u3 = tr("upconv3", up(self.upconv3, i4, size(x1)))
        i3 = tr("iconv3", self.iconv3(torch.cat([u3, x1, resize_nearest(d4, size(x1))], 1)))
        d3 = tr("disp3", head(self.disp3, i3))
        u2 = tr("upconv2", up(self.upconv2, i3, size(x0)))
        i2 = tr("iconv2", self.iconv2(torch.cat([u2, x0, resize_nearest(d3, size(x0))], 1)))
        d2 = tr("disp2", head(self.disp2, i2))
        u1 = tr("upconv1", up(self.upconv1, i2, (h, w)))
        i1 = tr("iconv1", self.iconv1(torch.cat([u1, resize_nearest(d2, (h, w))], 1)))
        d1 = tr("disp1", head(self.disp1, i1))
        return [resize_nearest(d, (h >> k, w >> k)) for k, d in enumerate((d1, d2, d3, d4))]

    def fold_(self):
        """Folds every batch norm into its conv (eval mode only), like DepthNet::fold."""
        self.encoder.fold_()
        for name in ("upconv5", "iconv5", "upconv4", "iconv4", "upconv3", "iconv3", "upconv2", "iconv2", "upconv1", "iconv1"):
            getattr(self, name).fold_()
        return self


class LitePose(nn.Module):
    """pose_net.rs LitePose: Lite0 on the snippet stacked on channels (stem 3N channels,
    always TF "same" padding), then Monodepth2's pose decoder up to the prediction: 1x1
    squeeze of the H/32 feature to 256, two 3x3 convs of 256, each with bias + ReLU."""

    def __init__(self, seq_len: int):
        super().__init__()
        self.encoder = LiteEncoder(3, "tf-same").stacked_(seq_len)
        self.squeeze = conv(LITE0_FEATURES[4], LITE_POSE_WIDTH, 1, 1, True)
        self.pose0 = conv(LITE_POSE_WIDTH, LITE_POSE_WIDTH, 3, 1, True)
        self.pose1 = conv(LITE_POSE_WIDTH, LITE_POSE_WIDTH, 3, 1, True)

    def forward(self, snippet):
        x = self.encoder(snippet)[-1]
        x = F.relu(self.squeeze(x))
        x = F.relu(self.pose0(x))
        return F.relu(self.pose1(x))

    def fold_(self):
        self.encoder.fold_()


class PoseNet(nn.Module):
    """pose_net.rs PoseNet: 7 stride-2 conv+BN+ReLU, 1x1 conv to 6(N-1), spatial mean, x0.01.
    With `encoder="efficientnet-lite0"` the seven units are replaced by LitePose (`convs`
    empty); the prediction, mean and scale stay."""

    def __init__(self, seq_len: int = 5, encoder: str = "geonet"):
        super().__init__()
        assert seq_len in (3, 5), f"PoseNet takes snippets of 3 or 5 frames, got {seq_len}"
        assert encoder in ("geonet", LITE0), f"unknown pose encoder {encoder!r}"
        channels = 3 * seq_len
        units = []
        if encoder == LITE0:
            channels = LITE_POSE_WIDTH
        else:
            for c, k in zip(POSE_CHANNELS, POSE_KERNELS):
                units.append(ConvBnRelu(channels, c, k, 2))
                channels = c
        self.convs = nn.ModuleList(units)
        self.lite = LitePose(seq_len) if encoder == LITE0 else None
        self.pred = conv(channels, 6 * (seq_len - 1), 1, 1, True)
        self.seq_len = seq_len

    def forward_stacked(self, snippet):
        b = snippet.shape[0]
        x = snippet
        if self.lite is not None:
            x = self.lite(x)
        for unit in self.convs:
            x = unit(x)
        x = self.pred(x)
        return x.mean(dim=(2, 3)).reshape(b, self.seq_len - 1, 6) * POSE_OUTPUT_SCALE

    def forward(self, reference, neighbours):
        assert len(neighbours) + 1 == self.seq_len
        return self.forward_stacked(torch.cat([reference, *neighbours], 1))

    def fold_(self):
        if self.lite is not None:
            self.lite.fold_()
        for u in self.convs:
            u.fold_()
        return self


class GeoNetModel(nn.Module):
    def __init__(self, encoder: str = "resnet50", seq_len: int = 5, height: int = 144, width: int = 256,
                 pose_encoder: str = "geonet", **depth_kwargs):
        super().__init__()
        self.depth = DepthNet(encoder, **depth_kwargs)
        self.pose = PoseNet(seq_len, pose_encoder)
        self.encoder_name, self.seq_len, self.height, self.width = encoder, seq_len, height, width
        self.pose_encoder = pose_encoder

    def predict_depth(self, images):
        """mod.rs GeoNetModel::predict_depth: 1 / disp of scale 0."""
        return self.depth(images)[0].reciprocal()

    def fold_(self):
        self.depth.fold_()
        self.pose.fold_()
        return self


def count_parameters(module: nn.Module) -> int:
    """Trainable parameters (BN running statistics are buffers, so not counted)."""
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------------------
# Checkpoints (src/model/checkpoint.rs)
# ----------------------------------------------------------------------------------------

def burn_to_torch_name(name: str) -> str:
    if name.endswith(".gamma"):
        return name[: -len("gamma")] + "weight"
    if name.endswith(".beta"):
        return name[: -len("beta")] + "bias"
    return name


def read_checkpoint_meta(path: str) -> dict:
    from safetensors import safe_open
    with safe_open(path, "pt") as f:
        meta = f.metadata()
    return json.loads(meta["indoor_geonet"])


def load_checkpoint(path: str) -> tuple[GeoNetModel, dict]:
    """Builds the model of an indoor-geonet checkpoint and loads its tensors; fails on any
    missing, unexpected or differently shaped tensor."""
    from safetensors.torch import load_file
    meta = read_checkpoint_meta(path)
    cfg = meta["model"]
    d = cfg["depth"]
    model = GeoNetModel(d["encoder"], cfg.get("snippet_len", cfg.get("seq_len")), cfg["height"], cfg["width"], pose_encoder=cfg.get("pose_encoder", "geonet"),
                        decoder_widths=d["decoder_widths"], disp_scale=d["disp_scale"],
                        min_disp=d["min_disp"], imagenet_input=d.get("imagenet_input", False),
                        lite_padding=d.get("lite_padding", "tf-same"))
    tensors = {burn_to_torch_name(k): v for k, v in load_file(path).items()}
    state = model.state_dict()
    expected = {k for k in state if not k.endswith("num_batches_tracked")}
    missing = sorted(expected - tensors.keys())
    unexpected = sorted(tensors.keys() - expected)
    wrong = sorted(k for k in expected & tensors.keys() if tuple(state[k].shape) != tuple(tensors[k].shape))
    if missing or unexpected or wrong:
        raise ValueError(f"{path}: missing {missing[:5]}, unexpected {unexpected[:5]}, wrong shape {wrong[:5]}")
    model.load_state_dict(tensors, strict=False)
    return model, meta


# ----------------------------------------------------------------------------------------
# Geometry (src/geometry)
# ----------------------------------------------------------------------------------------

MIN_PROJECTION_DEPTH_M = 1e-3


def pose_vec_to_transform(pose):
    """pose.rs pose_vec_to_transform: [B, 6] -> [B, 4, 4], angles clamped to [-pi, pi],
    R = Rx(rx) Ry(ry) Rz(rz)."""
    b = pose.shape[0]
    tx, ty, tz = pose[:, 0:1], pose[:, 1:2], pose[:, 2:3]
    rx, ry, rz = (pose[:, i:i + 1].clamp(-math.pi, math.pi) for i in (3, 4, 5))
    sx, cx = rx.sin(), rx.cos()
    sy, cy = ry.sin(), ry.cos()
    sz, cz = rz.sin(), rz.cos()
    zero, one = torch.zeros_like(tx), torch.ones_like(tx)
    rows = [
        torch.cat([cy * cz, -(cy * sz), sy, tx], 1),
        torch.cat([cx * sz + sx * sy * cz, cx * cz - sx * sy * sz, -(sx * cy), ty], 1),
        torch.cat([sx * sz - cx * sy * cz, sx * cz + cx * sy * sz, cx * cy, tz], 1),
        torch.cat([zero, zero, zero, one], 1),
    ]
    return torch.stack(rows, 1).reshape(b, 4, 4)


pose_vec_to_matrix = pose_vec_to_transform


def invert_transform(m):
    """pose.rs invert_transform: [[R, t], [0, 1]]^-1 = [[R^T, -R^T t], [0, 1]]."""
    rot_t = m[:, 0:3, 0:3].transpose(1, 2)
    trans_inv = -(rot_t @ m[:, 0:3, 3:4])
    return torch.cat([torch.cat([rot_t, trans_inv], 2), m[:, 3:4, :]], 1)


def pixel_grid(h: int, w: int, device=None, dtype=torch.float32):
    """projection.rs pixel_grid: [1, 3, H*W] of (x = j, y = i, 1), row-major."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device, dtype=dtype), torch.arange(w, device=device, dtype=dtype), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(h * w, device=device, dtype=dtype)], 0).unsqueeze(0)


def invert_intrinsics(k):
    fx, fy, cx, cy = k[:, 0:1, 0:1], k[:, 1:2, 1:2], k[:, 0:1, 2:3], k[:, 1:2, 2:3]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    inv_fx, inv_fy = fx.reciprocal(), fy.reciprocal()
    row0 = torch.cat([inv_fx, zero, -(cx * inv_fx)], 2)
    row1 = torch.cat([zero, inv_fy, -(cy * inv_fy)], 2)
    row2 = torch.cat([zero, zero, one], 2)
    return torch.cat([row0, row1, row2], 1)


def backproject(depth_m, k_inv):
    b, _, h, w = depth_m.shape
    grid = pixel_grid(h, w, depth_m.device, depth_m.dtype)
    rays = k_inv @ grid.expand(b, 3, h * w)
    return rays * depth_m.reshape(b, 1, h * w)


def project(points, k_dst, dst_from_src):
    points_dst = dst_from_src[:, 0:3, 0:3] @ points + dst_from_src[:, 0:3, 3:4]
    cam = k_dst @ points_dst
    z = cam[:, 2:3]
    return cam[:, 0:2] / z.clamp_min(MIN_PROJECTION_DEPTH_M), z


def rigid_flow(depth_ref_m, src_from_ref, k):
    b, _, h, w = depth_ref_m.shape
    pts = backproject(depth_ref_m, invert_intrinsics(k))
    pix, z = project(pts, k, src_from_ref)
    grid = pixel_grid(h, w, depth_ref_m.device, depth_ref_m.dtype)[:, 0:2]
    return (pix - grid).reshape(b, 2, h, w), z.reshape(b, 1, h, w)


def bilinear_sample(image, pix):
    """warp.rs bilinear_sample: grid_sample(bilinear, zeros, align_corners=True) on pixel
    coordinates normalised by W-1 and H-1."""
    h_in, w_in = image.shape[-2:]
    x = pix[:, 0:1] * (2.0 / (w_in - 1)) - 1.0
    y = pix[:, 1:2] * (2.0 / (h_in - 1)) - 1.0
    grid = torch.cat([x, y], 1).permute(0, 2, 3, 1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def in_image_bool(pix, h: int, w: int):
    pix = pix.detach()
    x, y = pix[:, 0:1], pix[:, 1:2]
    return (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)


@dataclass
class InverseWarp:
    image: torch.Tensor
    valid: torch.Tensor
    flow: torch.Tensor
    pix_in_src: torch.Tensor


def inverse_warp(src_image, depth_ref_m, src_from_ref, k, validity_mask: bool = True) -> InverseWarp:
    """warp.rs inverse_warp: I_hat(p) = I_src(K (R D_ref(p) K^-1 p + t))."""
    src_h, src_w = src_image.shape[-2:]
    _, _, h, w = depth_ref_m.shape
    flow, depth_in_src = rigid_flow(depth_ref_m, src_from_ref, k)
    grid = pixel_grid(h, w, flow.device, flow.dtype)[:, 0:2].reshape(1, 2, h, w)
    pix = flow + grid
    image = bilinear_sample(src_image, pix)
    if validity_mask:
        valid = ((depth_in_src.detach() > MIN_PROJECTION_DEPTH_M) & in_image_bool(pix, src_h, src_w)).to(flow.dtype)
    else:
        valid = torch.ones_like(depth_in_src.detach())
    return InverseWarp(image, valid, flow, pix)


# ----------------------------------------------------------------------------------------
# Losses (src/loss)
# ----------------------------------------------------------------------------------------

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def masked_mean(values, mask):
    c = values.shape[1]
    count = mask.sum() * c
    return (values * mask).sum() / count.clamp_min(1.0)


def mean3x3(x):
    return F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)


def ssim(x, y):
    mu_x, mu_y = mean3x3(x), mean3x3(y)
    sigma_x = mean3x3(x * x) - mu_x * mu_x
    sigma_y = mean3x3(y * y) - mu_y * mu_y
    sigma_xy = mean3x3(x * y) - mu_x * mu_y
    num = ((mu_x * mu_y) * 2.0 + SSIM_C1) * (sigma_xy * 2.0 + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def photometric_error(target, synthesised, ssim_weight: float):
    dssim = ((1.0 - ssim(target, synthesised)) * 0.5).clamp(0.0, 1.0)
    l1 = (target - synthesised).abs()
    return (dssim * ssim_weight + l1 * (1.0 - ssim_weight)).mean(dim=1, keepdim=True)


def edge_aware_smoothness(disp, image):
    dx = lambda t: t[:, :, :, 1:] - t[:, :, :, :-1]
    dy = lambda t: t[:, :, 1:, :] - t[:, :, :-1, :]
    wx = torch.exp(-dx(image).abs().mean(dim=1, keepdim=True))
    wy = torch.exp(-dy(image).abs().mean(dim=1, keepdim=True))
    return (dx(disp).abs() * wx).mean() + (dy(disp).abs() * wy).mean()


def flow_consistency(flow_fwd, flow_bwd, scale: int, alpha: float, beta: float):
    """consistency.rs: delta = f_f + f_b(p + f_f); non-occluded where
    2^k |delta| < max(alpha, beta 2^k |f_f|). Returns (error_px [B,1,H,W], mask)."""
    b, _, h, w = flow_fwd.shape
    grid = pixel_grid(h, w, flow_fwd.device, flow_fwd.dtype)[:, 0:2].reshape(1, 2, h, w)
    bwd_at = bilinear_sample(flow_bwd, flow_fwd + grid.expand(b, 2, h, w))
    delta = flow_fwd + bwd_at
    to_full = float(1 << scale)
    norm = lambda f: (f * f).sum(dim=1, keepdim=True).sqrt()
    delta_full = norm(delta.detach()) * to_full
    bound = (norm(flow_fwd.detach()) * (beta * to_full)).clamp_min(alpha)
    non_occluded = (delta_full < bound).to(delta.dtype)
    return delta.abs().mean(dim=1, keepdim=True), non_occluded


def _clean_depth(gt):
    gt = gt.detach()
    valid = torch.isfinite(gt) & (gt > 0)
    return gt.masked_fill(~valid, 0.0), valid.to(gt.dtype)


def downsample_depth(gt, size):
    cleaned, valid = _clean_depth(gt)
    s = F.adaptive_avg_pool2d(cleaned, size)
    c = F.adaptive_avg_pool2d(valid, size)
    return (s / c.clamp_min(1e-12)).masked_fill(~(c > 0), 0.0)


def supervision_loss(depth_m, depth_gt_m, n_frames: int, variant: str = "metric"):
    gt, valid = _clean_depth(depth_gt_m)
    if variant == "scale-aligned":
        count = valid.sum(dim=(1, 2, 3), keepdim=True).clamp_min(1.0)
        mean_pred = (depth_m * valid).sum(dim=(1, 2, 3), keepdim=True) / count
        mean_gt = gt.sum(dim=(1, 2, 3), keepdim=True) / count
        gt = gt * (mean_pred / mean_gt.clamp_min(1e-12))
    count = valid.sum()
    diff = (depth_m - gt) * valid
    mse = (diff * diff).sum() / count.clamp_min(1.0)
    has_any = (count > 0).to(mse.dtype)
    return (mse + 1e-12).sqrt() * n_frames * has_any


@dataclass
class LossConfig:
    """total.rs LossConfig::default (the paper's)."""
    photometric_weight: float = 1.0
    smoothness_weight: float = 0.5
    consistency_weight: float = 0.2
    supervision_weight: float = 1.0
    ssim_weight: float = 0.85
    consistency: bool = True
    consistency_alpha: float = 3.0
    consistency_beta: float = 0.05
    supervision: str = "metric"
    validity_mask: bool = True
    num_scales: int = 4


@dataclass
class ScaleBatch:
    frames: list
    disps: list
    intrinsics: torch.Tensor
    depth_gt: Optional[list] = None


def _per_neighbour_masked_mean(values, mask, n_groups: int):
    b, _, h, w = values.shape
    per = b // n_groups
    sums = (values * mask).reshape(n_groups, per * h * w).sum(dim=1)
    counts = mask.reshape(n_groups, per * h * w).sum(dim=1).clamp_min(1.0)
    return (sums / counts).mean()


def total_loss(scales, src_from_ref, config: LossConfig):
    """total.rs total_loss: returns dict of total, photometric, smoothness, consistency,
    supervision (each a 0-d tensor)."""
    n_frames = len(scales[0].frames)
    assert n_frames >= 3 and n_frames % 2 == 1 and len(src_from_ref) == n_frames - 1
    ref = n_frames // 2
    n_src = n_frames - 1
    fwd_pose = torch.cat(src_from_ref, 0)
    bwd_pose = invert_transform(fwd_pose)
    sums = None
    for k, s in enumerate(scales):
        nb = lambda v: [t for i, t in enumerate(v) if i != ref]
        rep = lambda t: torch.cat([t] * n_src, 0)
        img_ref = rep(s.frames[ref])
        img_src = torch.cat(nb(s.frames), 0)
        depth_ref = rep(s.disps[ref]).reciprocal()
        depth_src = torch.cat(nb(s.disps), 0).reciprocal()
        k_rep = torch.cat([s.intrinsics] * n_src, 0)
        fwd = inverse_warp(img_src, depth_ref, fwd_pose, k_rep, config.validity_mask)
        bwd = inverse_warp(img_ref, depth_src, bwd_pose, k_rep, config.validity_mask)
        if config.consistency:
            e_fwd, occ_fwd = flow_consistency(fwd.flow, bwd.flow, k, config.consistency_alpha, config.consistency_beta)
            e_bwd, occ_bwd = flow_consistency(bwd.flow, fwd.flow, k, config.consistency_alpha, config.consistency_beta)
            m_fwd = fwd.valid * occ_fwd
            m_bwd = bwd.valid * occ_bwd
            l_c = (_per_neighbour_masked_mean(e_fwd, m_fwd, n_src) + _per_neighbour_masked_mean(e_bwd, m_bwd, n_src)) * 0.5
        else:
            m_fwd, m_bwd = fwd.valid, bwd.valid
            l_c = torch.zeros((), dtype=fwd.valid.dtype, device=fwd.valid.device)
        pe_fwd = photometric_error(img_ref, fwd.image, config.ssim_weight)
        pe_bwd = photometric_error(img_src, bwd.image, config.ssim_weight)
        l_p = (masked_mean(pe_fwd, m_fwd) + masked_mean(pe_bwd, m_bwd)) * (n_src / 2.0)
        all_disp = torch.cat(s.disps, 0)
        all_img = torch.cat(s.frames, 0)
        l_d = edge_aware_smoothness(all_disp, all_img) / float(1 << k)
        if s.depth_gt is not None:
            l_w = supervision_loss(all_disp.reciprocal(), torch.cat(s.depth_gt, 0), n_frames, config.supervision)
        else:
            l_w = torch.zeros_like(l_p)
        terms = [l_p, l_d, l_c, l_w]
        sums = terms if sums is None else [a + b for a, b in zip(sums, terms)]
    p, d, c, w = sums
    total = p * config.photometric_weight + d * config.smoothness_weight + c * config.consistency_weight + w * config.supervision_weight
    return {"total": total, "photometric": p, "smoothness": d, "consistency": c, "supervision": w}


# ----------------------------------------------------------------------------------------
# Training step (src/train/step.rs, src/train/mod.rs)
# ----------------------------------------------------------------------------------------

NUM_SCALES = 4
TERM_NAMES = ("total", "photometric", "smoothness", "consistency", "supervision")


def intrinsics_at_scale(k_full, scale: int):
    """step.rs intrinsics_at_scale: diag(1/2^k, 1/2^k, 1) @ K."""
    if scale == 0:
        return k_full
    s = 1.0 / (1 << scale)
    diag = k_full.new_tensor([[s, 0.0, 0.0], [0.0, s, 0.0], [0.0, 0.0, 1.0]]).unsqueeze(0)
    return diag.expand(k_full.shape[0], 3, 3) @ k_full


def predict(model: GeoNetModel, frames):
    """step.rs predict: DepthNet on all frames stacked on the batch axis, PoseNet on the
    snippet (reference first); per-scale per-frame disparities and T_{r->s} per neighbour."""
    n = len(frames)
    ref = n // 2
    disps = [list(d.chunk(n, 0)) for d in model.depth(torch.cat(frames, 0))]
    neighbours = [f for i, f in enumerate(frames) if i != ref]
    pose_vecs = model.pose(frames[ref], neighbours)
    src_from_ref = [pose_vec_to_transform(pose_vecs[:, i]) for i in range(n - 1)]
    return disps, src_from_ref, pose_vecs


def batch_losses(model: GeoNetModel, frames, intrinsics, config: LossConfig, depth_gt=None):
    """step.rs batch_losses: predictions, area (adaptive average pool) image pyramid,
    intrinsics per scale, total loss."""
    disps, src_from_ref, _ = predict(model, frames)
    h, w = frames[0].shape[-2:]
    scales = []
    for k in range(max(1, min(config.num_scales, NUM_SCALES))):
        size = (h >> k, w >> k)
        rs = (lambda t: t) if k == 0 else (lambda t, size=size: F.adaptive_avg_pool2d(t, size))
        gt = None
        if depth_gt is not None:
            gt = [d if k == 0 else downsample_depth(d, size) for d in depth_gt]
        scales.append(ScaleBatch([rs(f) for f in frames], disps[k], intrinsics_at_scale(intrinsics, k), gt))
    return total_loss(scales, src_from_ref, config)


def make_adam(model: nn.Module, lr: float = 2e-4, impl: str = "default"):
    """The Rust trainer's Adam: beta1 0.9, beta2 0.999, epsilon 1e-8, no weight decay.
    `impl`: "default" (PyTorch's choice: the per-tensor loop on CPU), "foreach" or "fused"."""
    kwargs = {"foreach": True} if impl == "foreach" else {"fused": True} if impl == "fused" else {}
    return torch.optim.Adam(model.parameters(), lr=lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0, **kwargs)


def optimisation_step(model: GeoNetModel, optim, frames, intrinsics, config: LossConfig, depth_gt=None, bf16=False):
    """mod.rs optimisation_step: losses, the five terms read back and checked finite,
    backward, the gradient norm checked finite, then Adam. Returns (terms, grad_norm).
    `bf16`: the forward (networks and losses) under CPU autocast to bfloat16, PyTorch's
    own mixed-precision recipe (the counterpart of `train --precision bf16`)."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        terms = batch_losses(model, frames, intrinsics, config, depth_gt)
    values = torch.stack([terms[n].reshape(()) for n in TERM_NAMES]).tolist()
    for i in (1, 2, 3, 4, 0):
        if not math.isfinite(values[i]):
            raise FloatingPointError(f"the {TERM_NAMES[i]} loss is {values[i]}")
    optim.zero_grad(set_to_none=True)
    terms["total"].backward()
    grad_sq = sum(float((p.grad * p.grad).sum()) for p in model.parameters() if p.grad is not None)
    if not math.isfinite(grad_sq):
        raise FloatingPointError("a gradient is non-finite")
    optim.step()
    return dict(zip(TERM_NAMES, values)), math.sqrt(grad_sq)


def snippet_batch(n: int, b: int, h: int, w: int):
    """bench.rs snippet_batch: frames ((i * 2654435761) mod 1000) / 500 - 1 over
    [B, N, 3, H, W] row-major, K = (0.58 W, 1.92 H, W/2, H/2) per sample."""
    idx = torch.arange(b * n * 3 * h * w, dtype=torch.int64)
    data = ((idx * 2654435761) % 1000).to(torch.float32) / 500.0 - 1.0
    data = data.reshape(b, n, 3, h, w)
    frames = [data[:, i].contiguous() for i in range(n)]
    k = torch.tensor([[0.58 * w, 0.0, w / 2.0], [0.0, 1.92 * h, h / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float32)
    return frames, k.unsqueeze(0).repeat(b, 1, 1)
