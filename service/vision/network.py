"""The VIPose network (Ge & Loianno, IROS 2021) in torch: paper and lite presets.

Inputs and outputs (see :class:`VIPoseNet`):

- ``img_t``: the current camera image ``I_t`` cropped and resized to
  ``(in_h, in_w)``; ``img_r``: the render ``I^R_{t-1}`` of the object alone at
  the previous *estimate*, cropped with the same box. Both ``(B, 3, H, W)``
  float RGB in [0, 255] (a uint8 crop converted with ``.float()``).
- ``imu``: ``(B, 6, K)`` raw IMU samples, oldest first, ``[accel (3) m/s^2,
  gyro (3) rad/s]`` rotated into the heading-agnostic gravity-aligned frame (z
  along gravity, consistent through a sequence, as RoNIN).
- Output: the relative pose ``[t (3, metres, camera axes), w (3, radians,
  camera axes)]`` with ``R_t = exp(w) R_{t-1}``, ``t_t = t_{t-1} + t``
  (:func:`vipose.service.vision.geometry.apply_relative`).

Architecture (the paper): a FlowNetC visual branch (its conv layers, no flow
decoder) over the pair, a RoNIN 1D ResNet-18 over the IMU window, the two
flattened feature vectors concatenated, FC 256 -> FC 256 -> separate FC heads
for ``w`` and ``t``. A second head of the same shape on the visual features
alone is the stage-1 "pseudo output branch" (and the visual-only baseline).

Departures from the paper, each measured or argued:

- ``norm="batch"`` (default): BatchNorm after every visual conv. FlowNetC as
  published (FlowNetC, not FlowNetC-BN) has none; on CPU training budgets the
  unnormalised net learned nothing.
  ``norm="none"`` gives the published form (convs with biases).
- The heads regress normalised targets (``t / t_scale``, ``w / w_scale``) and
  :func:`pose_loss` weights them in those units (see there for why).
- The lite preset (:func:`lite_config`) is narrower and runs at 120x160 so that
  it is real-time on 2 CPU cores; the paper preset is the paper's geometry.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import pickle
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from os import PathLike
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "InertialBranch",
    "NetConfig",
    "PoseHead",
    "VISUAL_LAYERS",
    "VIPoseNet",
    "VisualBranch",
    "add_visibility_head",
    "correlation",
    "correlation_reference",
    "count_parameters",
    "fold_batchnorm",
    "imu_stats",
    "lite_config",
    "load_checkpoint",
    "paper_config",
    "pose_loss",
    "pseudo_exp_torch",
    "save_checkpoint",
    "split_visibility",
]

# Order of NetConfig.visual_widths (output channels of each FlowNetC layer).
VISUAL_LAYERS = (
    "conv1",
    "conv2",
    "conv3",
    "conv_redir",
    "conv3_1",
    "conv4",
    "conv4_1",
    "conv5",
    "conv5_1",
    "conv6",
)

_PRESETS = ("paper", "lite", "custom")
_NORMS = ("batch", "none")


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class NetConfig:
    """Every shape and scale of the network; ``asdict`` of it is JSON-able.

    Attributes:
        preset: ``"paper"``, ``"lite"`` or ``"custom"`` (a label: the fields
            below are what counts).
        in_h, in_w: crop size fed to the network (pixels).
        visual_widths: output channels of the FlowNetC layers, in the order of
            :data:`VISUAL_LAYERS`.
        max_disp, stride: correlation search radius and step, in pixels of the
            conv3 map (1/8 of the input). ``(2 * max_disp // stride + 1)^2``
            output channels (paper: 20, 2 -> 441).
        imu_len: IMU samples per window, ``K`` (paper: 200 = 1 s at 200 Hz).
        imu_channels: base width of the 1D ResNet-18 (RoNIN: 64 -> 64...512).
        fc: width of the two hidden FC layers of each head (paper: 256).
        dropout: dropout after each hidden FC layer (0 = off; the paper is silent).
        norm: ``"batch"`` (BatchNorm after every visual conv, default) or
            ``"none"`` (FlowNetC as published).
        w_scale: rotation scale (radians) the ``w`` head is normalised by:
            10 deg, the std of the paper's sampled Euler angles.
        t_scale: translation scale (metres) of the ``t`` head: 2 cm, the
            paper's sampled translation std.
        imu_mean, imu_std: per-channel IMU normalisation ``[gx, gy, gz, ax, ay,
            az]`` (rad/s, m/s^2; the order of ``imu_window.CHANNELS``) in the
            gravity-aligned frame. Defaults: a
            resting accelerometer with z up reads +9.81; overwrite them from
            data with :func:`imu_stats` (e.g. when the frame is z down).
        visibility_head: a small head on the visual features that predicts the
            share of the object visible in the camera crop (beyond the paper; see
            :meth:`VIPoseNet.forward`). Off in the paper and in older weights.
    """

    preset: str = "paper"
    in_h: int = 240
    in_w: int = 320
    visual_widths: tuple[int, ...] = (64, 128, 256, 32, 256, 512, 512, 512, 512, 1024)
    max_disp: int = 20
    stride: int = 2
    imu_len: int = 200
    imu_channels: int = 64
    fc: int = 256
    dropout: float = 0.0
    norm: str = "batch"
    w_scale: float = 0.17
    t_scale: float = 0.02
    imu_mean: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 9.81)
    imu_std: tuple[float, ...] = (1.0, 1.0, 1.0, 2.0, 2.0, 2.0)
    visibility_head: bool = False

    def __post_init__(self) -> None:
        # JSON round trips give lists; keep the dataclass hashable and frozen-safe.
        for name in ("visual_widths", "imu_mean", "imu_std"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "imu_mean", tuple(float(v) for v in self.imu_mean))
        object.__setattr__(self, "imu_std", tuple(float(v) for v in self.imu_std))
        if self.preset not in _PRESETS:
            raise ValueError(f"preset must be one of {_PRESETS}, got {self.preset!r}")
        if self.norm not in _NORMS:
            raise ValueError(f"norm must be one of {_NORMS}, got {self.norm!r}")
        if len(self.visual_widths) != len(VISUAL_LAYERS):
            raise ValueError(
                f"visual_widths needs {len(VISUAL_LAYERS)} entries {VISUAL_LAYERS}, "
                f"got {len(self.visual_widths)}"
            )
        if min(self.visual_widths) < 1 or self.imu_channels < 1 or self.fc < 1:
            raise ValueError("channel widths must be positive")
        if self.in_h < 8 or self.in_w < 8 or self.imu_len < 1:
            raise ValueError("input sizes too small")
        if self.max_disp < 0 or self.stride < 1 or self.max_disp % self.stride:
            raise ValueError("max_disp must be a non-negative multiple of stride")
        if len(self.imu_mean) != 6 or len(self.imu_std) != 6:
            raise ValueError("imu_mean and imu_std need 6 entries [gyro(3), accel(3)]")
        if min(self.imu_std) <= 0 or self.w_scale <= 0 or self.t_scale <= 0:
            raise ValueError("imu_std, w_scale and t_scale must be positive")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("dropout must be in [0, 1)")

    # Derived sizes (a k-odd conv with padding (k-1)//2 and stride 2 maps n -> ceil(n/2)).
    @property
    def corr_channels(self) -> int:
        """Correlation output channels, ``(2 * max_disp / stride + 1)^2``."""
        return (2 * (self.max_disp // self.stride) + 1) ** 2

    @property
    def conv3_hw(self) -> tuple[int, int]:
        """(h, w) of the conv3 maps the correlation compares (1/8 of the input)."""
        return math.ceil(self.in_h / 8), math.ceil(self.in_w / 8)

    @property
    def conv6_hw(self) -> tuple[int, int]:
        """(h, w) of the last visual map (1/64 of the input)."""
        return math.ceil(self.in_h / 64), math.ceil(self.in_w / 64)

    @property
    def visual_dim(self) -> int:
        """Length of the flattened visual feature vector."""
        h, w = self.conv6_hw
        return self.visual_widths[-1] * h * w

    @property
    def inertial_len(self) -> int:
        """Length of the last 1D ResNet map: ``ceil(K / 32)`` (stem, pool, 3 strides)."""
        return math.ceil(self.imu_len / 32)

    @property
    def inertial_dim(self) -> int:
        """Length of the flattened inertial feature vector."""
        return 8 * self.imu_channels * self.inertial_len

    def to_dict(self) -> dict[str, Any]:
        """``asdict`` with lists for tuples (plain JSON types)."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NetConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error, not ignored."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown NetConfig fields: {sorted(unknown)}")
        return cls(**dict(d))


def paper_config(**overrides: Any) -> NetConfig:
    """The paper's geometry: 240x320 crops, FlowNetC widths, 441-channel
    correlation (max_disp 20, stride 2 on the 30x40 conv3 map), RoNIN's
    64-channel 1D ResNet-18 on 200 samples, FC 256."""
    return dataclasses.replace(NetConfig(preset="paper"), **overrides)


def lite_config(**overrides: Any) -> NetConfig:
    """Real-time-on-CPU preset, chosen by measurement (``vipose-bench-network``;
    the timings are in docs/performance.md, "Network").

    - 120x160 crops (a quarter of the paper's pixels; the paper-width net is
      still too slow there).
    - FlowNetC widths / 4: 16, 32, 64 | 81 + 8 -> 64, 128, 128, 128, 128, 256
      (widths / 2 cost 2.5-3x the visual time).
    - Correlation scaled to the 15x20 conv3 map: max_disp 4, stride 1 -> 81
      channels, +-32 input pixels (+-20 % of the crop width); the paper's
      2-cm / 10-deg inter-frame motions move the object ~1-2 conv3 pixels.
    - 1D ResNet-18 with 32 base channels (32...256; 0.96 M parameters)
      instead of RoNIN's 64 (3.8 M): without RoNIN's pre-trained weights there
      is nothing to keep the width for, and it is the price of the 5-ms budget.

    3.28 M parameters (two heads included).
    """
    base = NetConfig(
        preset="lite",
        in_h=120,
        in_w=160,
        visual_widths=(16, 32, 64, 8, 64, 128, 128, 128, 128, 256),
        max_disp=4,
        stride=1,
        imu_channels=32,
    )
    return dataclasses.replace(base, **overrides)


def imu_stats(imu: np.ndarray | Tensor, channel_axis: int = 1) -> tuple[tuple, tuple]:
    """Per-channel (mean, std) of IMU data, to overwrite ``imu_mean``/``imu_std``.

    ``imu``: ``(B, 6, K)`` windows (``channel_axis=1``) or ``(N, 6)`` samples
    (``channel_axis=1`` too), raw units in the gravity-aligned frame. A channel
    with (near) zero spread gets std 1 so that normalising never divides by 0.
    Use: ``dataclasses.replace(cfg, imu_mean=m, imu_std=s)``.
    """
    a = np.asarray(imu.detach().cpu() if isinstance(imu, Tensor) else imu, dtype=np.float64)
    a = np.moveaxis(a, channel_axis, -1).reshape(-1, a.shape[channel_axis])
    if a.shape[1] != 6:
        raise ValueError(f"expected 6 IMU channels, got {a.shape[1]}")
    mean = a.mean(axis=0)
    std = a.std(axis=0)
    std = np.where(std < 1e-6, 1.0, std)
    return tuple(float(v) for v in mean), tuple(float(v) for v in std)


# --------------------------------------------------------------------------- correlation


def _check_corr_inputs(f1: Tensor, f2: Tensor, max_disp: int, stride: int) -> None:
    if f1.shape != f2.shape or f1.dim() != 4:
        raise ValueError(f"need two (B, C, H, W) maps of one shape, got {f1.shape}, {f2.shape}")
    if max_disp < 0 or stride < 1 or max_disp % stride:
        raise ValueError("max_disp must be a non-negative multiple of stride")


def correlation_reference(f1: Tensor, f2: Tensor, max_disp: int, stride: int) -> Tensor:
    """FlowNetC's correlation (kernel 1), the slow and obviously correct way.

    ``out[b, k, y, x] = sum_c f1[b, c, y, x] * f2[b, c, y + dy, x + dx] / C`` for
    the displacements ``dy, dx`` in ``-max_disp, -max_disp + stride, ...,
    max_disp``, channel ``k = iy * D + ix`` (dy outer, dx inner, as FlowNetC's
    kernel), ``D = 2 * max_disp / stride + 1``. ``f2`` is zero outside the map,
    so out-of-bounds displacements give 0. Returns ``(B, D*D, H, W)``.
    """
    _check_corr_inputs(f1, f2, max_disp, stride)
    _, c, h, w = f1.shape
    f2p = F.pad(f2, (max_disp, max_disp, max_disp, max_disp))
    outs = []
    for dy in range(-max_disp, max_disp + 1, stride):
        for dx in range(-max_disp, max_disp + 1, stride):
            shifted = f2p[
                :, :, max_disp + dy : max_disp + dy + h, max_disp + dx : max_disp + dx + w
            ]
            outs.append((f1 * shifted).sum(dim=1))
    return torch.stack(outs, dim=1) / c


_INDEX_CACHE: dict[tuple, Tensor] = {}


def _corr_index(h: int, w: int, max_disp: int, stride: int, device: torch.device) -> Tensor:
    """(H*W, D*D) flat index into f2's positions; H*W marks out-of-bounds."""
    # int(): under torch.jit.trace the sizes arrive as 0-d tensors; the index is
    # a constant of the traced graph (one input size per model).
    h, w = int(h), int(w)
    key = (h, w, max_disp, stride, str(device))
    idx = _INDEX_CACHE.get(key)
    if idx is None:
        d = np.arange(-max_disp, max_disp + 1, stride)
        ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        qy = ys.reshape(-1, 1, 1) + d.reshape(1, -1, 1)  # (N, D, 1): dy outer
        qx = xs.reshape(-1, 1, 1) + d.reshape(1, 1, -1)  # (N, 1, D): dx inner
        inside = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
        flat = np.where(inside, qy * w + qx, h * w).reshape(h * w, -1)
        # A normal tensor even when first built under inference_mode, so the
        # cached index can be reused by a later forward that records gradients.
        with torch.inference_mode(False):
            idx = torch.as_tensor(flat, dtype=torch.long, device=device)
        if len(_INDEX_CACHE) > 64:  # many input sizes: don't grow without bound
            _INDEX_CACHE.clear()
        _INDEX_CACHE[key] = idx
    return idx


def correlation(f1: Tensor, f2: Tensor, max_disp: int, stride: int) -> Tensor:
    """FlowNetC correlation, fast form: all-pairs matrix product, then gather.

    Same definition, channel order and zero padding as
    :func:`correlation_reference`. One ``(H*W, C) @ (C, H*W)`` product per batch
    item computes every dot product, and a gather picks each position's window
    (a zero column stands for positions outside the map). On CPU this is
    ~14x faster than the loop of shifted products (docs/performance.md), because
    one large GEMM beats 441 memory-bound multiply-adds even though it computes
    ~(H*W) / D^2 more products than needed. Memory is ``B * (H*W)^2`` values:
    fine at the conv3 maps of 240x320 (1200 positions); quadratic for much larger maps.
    Gradients flow through the product and the gather (a scatter-add).
    """
    _check_corr_inputs(f1, f2, max_disp, stride)
    b, c, h, w = f1.shape
    n = h * w
    a = f1.reshape(b, c, n).transpose(1, 2)  # (B, N, C)
    allpairs = torch.bmm(a, f2.reshape(b, c, n))  # (B, N, N)
    allpairs = F.pad(allpairs, (0, 1))  # column N = 0 for out-of-bounds
    idx = _corr_index(h, w, max_disp, stride, f1.device)
    out = torch.gather(allpairs, 2, idx.unsqueeze(0).expand(b, -1, -1))  # (B, N, D*D)
    return (out / c).transpose(1, 2).reshape(b, -1, h, w)


# --------------------------------------------------------------------------- branches


def _conv_block(cin: int, cout: int, k: int, stride: int, norm: str) -> nn.Sequential:
    """FlowNet's conv: k x k, 'same' padding, LeakyReLU(0.1); BN before the
    activation when ``norm == "batch"`` (then the conv bias is redundant)."""
    bn = norm == "batch"
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride, (k - 1) // 2, bias=not bn)]
    if bn:
        layers.append(nn.BatchNorm2d(cout))
    layers.append(nn.LeakyReLU(0.1, inplace=True))
    return nn.Sequential(*layers)


class VisualBranch(nn.Module):
    """FlowNetC's convolutional layers over an image pair -> flat feature vector.

    conv1 7x7/2, conv2 5x5/2, conv3 5x5/2 run on both images with shared
    weights; the correlation of the two conv3 maps (LeakyReLU'd, as FlowNetC)
    is concatenated after conv_redir (1x1) of the first image's conv3 map, then
    conv3_1 3x3, conv4 3x3/2, conv4_1, conv5 3x3/2, conv5_1, conv6 3x3/2.

    The first image is ``img_t`` (the camera crop), so correlation channel
    ``(dy, dx)`` at ``p`` compares the camera crop at ``p`` with the render at
    ``p + (dy, dx)``.
    """

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = dict(zip(VISUAL_LAYERS, cfg.visual_widths, strict=True))
        n = cfg.norm
        self.conv1 = _conv_block(3, c["conv1"], 7, 2, n)
        self.conv2 = _conv_block(c["conv1"], c["conv2"], 5, 2, n)
        self.conv3 = _conv_block(c["conv2"], c["conv3"], 5, 2, n)
        self.conv_redir = _conv_block(c["conv3"], c["conv_redir"], 1, 1, n)
        self.corr_act = nn.LeakyReLU(0.1)
        self.conv3_1 = _conv_block(c["conv_redir"] + cfg.corr_channels, c["conv3_1"], 3, 1, n)
        self.conv4 = _conv_block(c["conv3_1"], c["conv4"], 3, 2, n)
        self.conv4_1 = _conv_block(c["conv4"], c["conv4_1"], 3, 1, n)
        self.conv5 = _conv_block(c["conv4_1"], c["conv5"], 3, 2, n)
        self.conv5_1 = _conv_block(c["conv5"], c["conv5_1"], 3, 1, n)
        self.conv6 = _conv_block(c["conv5_1"], c["conv6"], 3, 2, n)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, a=0.1, nonlinearity="leaky_relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, img_t: Tensor, img_r: Tensor) -> Tensor:
        """``(B, 3, H, W)`` RGB in [0, 255] twice -> ``(B, visual_dim)``."""
        b = img_t.shape[0]
        # One pass over the stacked pair: the shared layers see a batch of 2B,
        # which is faster than two calls at batch 1. (In training, BatchNorm
        # statistics are then pooled over camera crops and renders alike.)
        x = torch.cat([img_t, img_r], dim=0) / 255.0 - 0.5
        x = self.conv3(self.conv2(self.conv1(x)))
        f_t, f_r = x[:b], x[b:]
        corr = self.corr_act(correlation(f_t, f_r, self.cfg.max_disp, self.cfg.stride))
        x = torch.cat([self.conv_redir(f_t), corr], dim=1)
        x = self.conv4_1(self.conv4(self.conv3_1(x)))
        x = self.conv6(self.conv5_1(self.conv5(x)))
        return x.flatten(1)


class _BasicBlock1D(nn.Module):
    """ResNet basic block in 1D: two k3 convs with BN, identity or 1x1 shortcut."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm1d(cout)
        self.conv2 = nn.Conv1d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm1d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv1d(cin, cout, 1, stride, bias=False), nn.BatchNorm1d(cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + skip)


class InertialBranch(nn.Module):
    """RoNIN's 1D ResNet-18 over an IMU window -> flat feature vector.

    Stem: conv k7/s2 + BN + ReLU + max-pool k3/s2; four stages of two basic
    blocks, widths ``base * (1, 2, 4, 8)``, strides 1, 2, 2, 2. The last conv
    map ``(B, 8 * base, ceil(K / 32))`` is flattened (the paper; RoNIN's own
    FC output block is not used).

    Input ``(B, 6, K)``: raw ``[gyro rad/s, accel m/s^2]`` (the order of
    :data:`.imu_window.CHANNELS`, RoNIN's) in the
    gravity-aligned frame; normalised here with ``cfg.imu_mean/imu_std``.
    """

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        base = cfg.imu_channels
        # Non-persistent: the config (saved in checkpoints' meta) is the one source of truth.
        self.register_buffer("imu_mean", torch.tensor(cfg.imu_mean).view(1, 6, 1), persistent=False)
        self.register_buffer("imu_std", torch.tensor(cfg.imu_std).view(1, 6, 1), persistent=False)
        self.stem = nn.Sequential(
            nn.Conv1d(6, base, 7, 2, 3, bias=False),
            nn.BatchNorm1d(base),
            nn.ReLU(inplace=True),
            nn.MaxPool1d(3, 2, 1),
        )
        stages = []
        cin = base
        for i, stride in enumerate((1, 2, 2, 2)):
            cout = base * 2**i
            stages.append(
                nn.Sequential(_BasicBlock1D(cin, cout, stride), _BasicBlock1D(cout, cout, 1))
            )
            cin = cout
        self.layers = nn.Sequential(*stages)
        for m in self.modules():
            if isinstance(m, nn.Conv1d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, imu: Tensor) -> Tensor:
        """``(B, 6, K)`` raw IMU -> ``(B, inertial_dim)``."""
        x = (imu - self.imu_mean) / self.imu_std
        return self.layers(self.stem(x)).flatten(1)


class PoseHead(nn.Module):
    """FC ``fc`` -> ReLU -> FC ``fc`` -> ReLU, then separate FC heads for w and t.

    Returns ``(B, 6)`` *normalised* ``[t / t_scale, w / w_scale]``.
    """

    def __init__(self, in_dim: int, fc: int, dropout: float = 0.0) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Linear(in_dim, fc), nn.ReLU(inplace=True)]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        layers += [nn.Linear(fc, fc), nn.ReLU(inplace=True)]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        self.trunk = nn.Sequential(*layers)
        self.fc_t = nn.Linear(fc, 3)
        self.fc_w = nn.Linear(fc, 3)

    def forward(self, x: Tensor) -> Tensor:
        h = self.trunk(x)
        return torch.cat([self.fc_t(h), self.fc_w(h)], dim=1)


#: Hidden width of the visibility head (:attr:`NetConfig.visibility_head`).
VISIBILITY_FC = 64


class VIPoseNet(nn.Module):
    """VIPose: visual branch + inertial branch + output heads.

    Submodules: ``visual`` (:class:`VisualBranch`), ``inertial``
    (:class:`InertialBranch`), ``head_visual`` (the stage-1 pseudo output
    branch on visual features only), ``head_fused`` (the stage-2 output
    branch on ``[visual, inertial]`` features, trained from its random init)
    and, with ``cfg.visibility_head``, ``head_vis`` (FC 64 -> ReLU -> FC 1 on
    the visual features: the logit of the visible share of the object).
    """

    def __init__(self, cfg: NetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else paper_config()
        self.bn_folded = False  # set by fold_batchnorm() on its inference copy
        self.visual = VisualBranch(self.cfg)
        self.inertial = InertialBranch(self.cfg)
        self.head_visual = PoseHead(self.cfg.visual_dim, self.cfg.fc, self.cfg.dropout)
        self.head_fused = PoseHead(
            self.cfg.visual_dim + self.cfg.inertial_dim, self.cfg.fc, self.cfg.dropout
        )
        if self.cfg.visibility_head:
            self.head_vis = nn.Sequential(nn.Linear(self.cfg.visual_dim, VISIBILITY_FC),
                                          nn.ReLU(inplace=True), nn.Linear(VISIBILITY_FC, 1))
        self.register_buffer(
            "out_scale",
            torch.tensor([self.cfg.t_scale] * 3 + [self.cfg.w_scale] * 3).view(1, 6),
            persistent=False,
        )

    def forward(self, img_t: Tensor, img_r: Tensor, imu: Tensor | None = None) -> Tensor:
        """Relative pose ``(B, 6)`` = ``[t (m, camera axes), w (rad, camera axes)]``;
        with ``cfg.visibility_head``, ``(B, 7)``: a last column with the predicted
        visible share of the object in ``img_t`` (0-1; :func:`split_visibility`).

        Args:
            img_t: ``(B, 3, in_h, in_w)`` camera crop ``I_t``, RGB float in [0, 255].
            img_r: same shape, render ``I^R_{t-1}`` of the previous estimate.
            imu: ``(B, 6, imu_len)`` raw ``[gyro rad/s, accel m/s^2]``
                (``imu_window.CHANNELS``) in the
                gravity-aligned frame, oldest sample first, or ``(1, 6, imu_len)``:
                one window shared by all B crops (the objects of one rig), whose
                inertial features are then computed once; ``None`` uses the
                visual-only head (stage 1 / the visual-only baseline).
        """
        cfg = self.cfg
        expect = (3, cfg.in_h, cfg.in_w)
        if tuple(img_t.shape[1:]) != expect or img_r.shape != img_t.shape:
            raise ValueError(
                f"images must be (B, {expect[0]}, {expect[1]}, {expect[2]}), "
                f"got {tuple(img_t.shape)} and {tuple(img_r.shape)}"
            )
        if imu is not None and (imu.ndim != 3 or imu.shape[0] not in (1, img_t.shape[0])
                                or tuple(imu.shape[1:]) != (6, cfg.imu_len)):
            raise ValueError(
                f"imu must be (B, 6, {cfg.imu_len}) with B={img_t.shape[0]}, or "
                f"(1, 6, {cfg.imu_len}) shared, got {tuple(imu.shape)}"
            )
        feat = self.visual(img_t, img_r)
        return self.with_visibility(self.from_features(feat, imu), feat)

    def with_visibility(self, pose: Tensor, feat: Tensor) -> Tensor:
        """``pose`` (B, 6) with the visibility head's probability appended as a
        seventh column when the model has that head; else ``pose`` unchanged."""
        if not self.cfg.visibility_head:
            return pose
        return torch.cat([pose, torch.sigmoid(self.head_vis(feat))], dim=1)

    def from_features(self, feat: Tensor, imu: Tensor | None = None) -> Tensor:
        """The rest of :meth:`forward` after the visual branch: ``feat`` is its
        ``(B, visual_dim)`` output; inertial branch and head, output in metres /
        radians. (Split so that the visual branch alone can run in another
        precision: :class:`~vipose.service.vision.refiner.NetworkPredictor`.)
        ``imu`` may be one window shared by all (batch 1): broadcast after the
        inertial branch, which is per sample in eval mode, so that is exact."""
        if imu is None:
            out = self.head_visual(feat)
        else:
            # expand, not a branch on the batch size: a trace keeps both cases.
            inertial = self.inertial(imu).expand(feat.shape[0], -1)
            out = self.head_fused(torch.cat([feat, inertial], dim=1))
        return out * self.out_scale


def split_visibility(out: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """A forward's output (B, 6) or (B, 7) -> the poses (B, 6) and the predicted
    visible shares (B,), or None without the visibility head."""
    out = np.asarray(out)
    if out.ndim != 2 or out.shape[1] not in (6, 7):
        raise ValueError(f"network output must be (B, 6) or (B, 7), got {out.shape}")
    return (out, None) if out.shape[1] == 6 else (out[:, :6], out[:, 6])


def add_visibility_head(model: VIPoseNet, seed: int = 0) -> VIPoseNet:
    """A copy of ``model`` with a freshly initialised visibility head (weights
    otherwise the same); ``model`` itself when it has one already."""
    if model.cfg.visibility_head:
        return model
    torch.manual_seed(seed)
    new = VIPoseNet(dataclasses.replace(model.cfg, visibility_head=True))
    missing, unexpected = new.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not k.startswith("head_vis.") for k in missing):
        raise ValueError(f"state dict does not fit: missing {missing}, unexpected {unexpected}")
    dev = next(model.parameters()).device
    return new.to(dev).train(model.training)


# --------------------------------------------------------------------------- loss, pose map


def pose_loss(
    pred: Tensor,
    target: Tensor,
    cfg: NetConfig,
    lambda_w: float = 1.0,
    lambda_t: float = 1.0,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The paper's loss ``l1 |w - w_gt|_2 + l2 |t - t_gt|_2``, mean over the batch.

    ``pred`` and ``target`` are ``(B, 6)`` ``[t (m), w (rad)]``. The norms are
    taken on normalised vectors ``w / w_scale`` and ``t / t_scale``: the motions
    the tracker sees are ~0.17 rad and ~0.02 m, so in raw units the
    translation term would be ~10x smaller than the rotation term and, with the
    paper's ``l1 = l2 = 1``, translation would be all but ignored. Normalised,
    both terms are O(1) at the training distribution and ``l = 1`` means
    "equal weight". (Unsquared norms, as the paper; their gradient at an exact
    zero error is 0.)

    Returns ``(loss, parts)``: ``parts`` holds detached batch means of the
    normalised terms ``"w"``, ``"t"`` and the raw errors ``"w_rad"``, ``"t_m"``.
    """
    if pred.shape != target.shape or pred.shape[-1] != 6:
        raise ValueError(f"pred and target must be (B, 6), got {pred.shape}, {target.shape}")
    dt = pred[:, :3] - target[:, :3]
    dw = pred[:, 3:] - target[:, 3:]
    lt = torch.linalg.vector_norm(dt / cfg.t_scale, dim=1)
    lw = torch.linalg.vector_norm(dw / cfg.w_scale, dim=1)
    loss = lambda_w * lw.mean() + lambda_t * lt.mean()
    parts = {
        "w": lw.mean().detach(),
        "t": lt.mean().detach(),
        "w_rad": (lw.mean() * cfg.w_scale).detach(),
        "t_m": (lt.mean() * cfg.t_scale).detach(),
    }
    return loss, parts


def pseudo_exp_torch(v: Tensor) -> Tensor:
    """Batched :func:`geometry.pseudo_exp`: ``(B, 6)`` ``[t, w]`` -> ``(B, 4, 4)``.

    ``R`` is Rodrigues of ``w`` (radians); ``t`` (metres) is used as is. Taylor
    series below 1e-4 rad keep tiny angles exact and gradients finite at 0.
    """
    if v.dim() != 2 or v.shape[1] != 6:
        raise ValueError(f"v must be (B, 6), got {tuple(v.shape)}")
    t, w = v[:, :3], v[:, 3:]
    th2 = (w * w).sum(dim=1)
    small = th2 < 1e-8
    th2_safe = torch.where(small, torch.ones_like(th2), th2)
    th = torch.sqrt(th2_safe)
    a = torch.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - torch.cos(th)) / th2_safe)
    zero = torch.zeros_like(w[:, 0])
    wx, wy, wz = w.unbind(dim=1)
    W = torch.stack(
        [zero, -wz, wy, wz, zero, -wx, -wy, wx, zero],
        dim=1,
    ).view(-1, 3, 3)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(W)
    R = eye + a.view(-1, 1, 1) * W + b.view(-1, 1, 1) * (W @ W)
    T = torch.zeros(v.shape[0], 4, 4, dtype=v.dtype, device=v.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _fold_into(conv: nn.Conv1d | nn.Conv2d, bn: nn.BatchNorm1d | nn.BatchNorm2d) -> None:
    # Eval BN is y = (x - mean) / sqrt(var + eps) * gamma + beta: a per-channel affine map
    # that the conv's weight and bias absorb exactly.
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    shape = (-1,) + (1,) * (conv.weight.dim() - 1)
    bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
    conv.weight = nn.Parameter(conv.weight.detach() * scale.view(shape))
    conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias.detach())


def fold_batchnorm(model: VIPoseNet) -> VIPoseNet:
    """An inference copy of ``model`` with every BatchNorm folded into its conv.

    Same outputs as ``model.eval()`` up to float rounding, ~15 % faster at
    batch 1 on 2 CPU threads (the lite preset: 30 fewer small ops). The copy is
    in eval mode, keeps ``model``'s device, and cannot be checkpointed (its
    state dict has conv biases and no BN): save the original.
    """
    folded = copy.deepcopy(model).eval()
    for mod in list(folded.modules()):
        if isinstance(mod, nn.Sequential):
            for i in range(len(mod) - 1):
                if isinstance(mod[i], nn.Conv1d | nn.Conv2d) and isinstance(
                    mod[i + 1], nn.BatchNorm1d | nn.BatchNorm2d
                ):
                    _fold_into(mod[i], mod[i + 1])
                    mod[i + 1] = nn.Identity()
        elif isinstance(mod, _BasicBlock1D):
            _fold_into(mod.conv1, mod.bn1)
            _fold_into(mod.conv2, mod.bn2)
            mod.bn1, mod.bn2 = nn.Identity(), nn.Identity()
    folded.bn_folded = True
    return folded


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (buffers such as BN running stats excluded)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


# --------------------------------------------------------------------------- checkpoints

CHECKPOINT_FORMAT = "vipose-network"
_CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that is not a VIPose network, unsafe, or inconsistent."""


def _code_version() -> str:
    try:
        from importlib.metadata import version

        return version("vipose")
    except Exception:  # not installed: the meta still loads
        return "unknown"


def save_checkpoint(
    path: str | PathLike,
    model: VIPoseNet,
    meta: Mapping[str, Any] | None = None,
    dtype: torch.dtype = torch.float32,
) -> dict[str, Any]:
    """Write ``model`` and its description to one file; returns the full meta.

    The file is ``torch.save`` of a plain dict (format tag, meta as a JSON
    string, state dict of tensors) so that :func:`load_checkpoint` can read it
    with ``weights_only=True``. ``meta`` is the caller's JSON-able record —
    expected keys: ``object_mesh_hash`` (or ``"generic"``), ``training_command``,
    ``stage``, ``metrics`` — completed here with ``config``, ``preset``,
    ``input_hw``, ``imu_mean``, ``imu_std``, ``storage_dtype``, ``code_version``
    and ``torch_version`` (the caller's values win for code_version).

    ``dtype=torch.float16`` halves the file for shipping: floating tensors are
    stored in half precision (integer buffers untouched) and loaded back as
    float32.
    """
    if getattr(model, "bn_folded", False):
        raise ValueError("refusing to checkpoint a fold_batchnorm() copy: save the original model")
    if dtype not in (torch.float32, torch.float16):
        raise ValueError("dtype must be torch.float32 or torch.float16")
    cfg = model.cfg
    full: dict[str, Any] = {
        "object_mesh_hash": "generic",
        "training_command": None,
        "stage": None,
        "metrics": {},
        "code_version": _code_version(),
    }
    full.update(dict(meta or {}))
    full.update(
        {
            "config": cfg.to_dict(),
            "preset": cfg.preset,
            "input_hw": [cfg.in_h, cfg.in_w],
            "imu_mean": list(cfg.imu_mean),
            "imu_std": list(cfg.imu_std),
            "storage_dtype": "float16" if dtype == torch.float16 else "float32",
            "torch_version": torch.__version__,
        }
    )
    try:
        meta_json = json.dumps(full)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint meta must be JSON-serialisable: {e}") from e
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().to("cpu")
        state[k] = v.to(dtype) if v.is_floating_point() else v
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "version": _CHECKPOINT_VERSION,
            "meta": meta_json,
            "state_dict": state,
        },
        path,
    )
    return full


def load_checkpoint(
    path: str | PathLike, map_location: str | torch.device = "cpu"
) -> tuple[VIPoseNet, dict[str, Any]]:
    """Read a :func:`save_checkpoint` file -> ``(model in eval mode, meta)``.

    Loads with ``torch.load(weights_only=True)``: only tensors and plain
    containers are unpickled, so a crafted file cannot run code (it is refused
    with :class:`CheckpointError`). The model is rebuilt from ``meta["config"]``
    and every state-dict key and shape must match it exactly.
    """
    try:
        raw = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message suggests weights_only=False, which is what must not be done
        # with an untrusted file; keep only its diagnosis ("Unsupported global: ...").
        why = next(
            (ln.split(" was not")[0].strip() for ln in str(e).splitlines() if "Unsupported" in ln),
            "not loadable",
        )
        raise CheckpointError(
            f"{path}: refused to load: not a plain-tensor checkpoint ({why}). It is corrupt "
            "or holds Python objects that could run code when unpickled; do not load it "
            "with weights_only=False unless you trust its source."
        ) from e
    except FileNotFoundError:
        raise
    except Exception as e:  # torch.load raises many types on junk (struct.error, ...)
        raise CheckpointError(f"{path}: not a readable torch checkpoint: {e}") from e
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    if raw.get("version") != _CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: unsupported checkpoint version {raw.get('version')!r}")
    try:
        meta = json.loads(raw["meta"])
        cfg = NetConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad meta/config: {e}") from e
    state = raw.get("state_dict")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: no state_dict")
    model = VIPoseNet(cfg)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    wrong = [
        f"{k}: file {tuple(state[k].shape)} vs config {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and (not isinstance(state[k], Tensor) or state[k].shape != v.shape)
    ]
    if missing or extra or wrong:
        problems = [f"missing {missing[:5]}"] if missing else []
        problems += [f"unexpected {extra[:5]}"] if extra else []
        problems += [f"shape mismatch {wrong[:5]}"] if wrong else []
        raise CheckpointError(
            f"{path}: state dict does not match its config ({cfg.preset}, "
            f"{cfg.in_h}x{cfg.in_w}): " + "; ".join(problems)
        )
    model.load_state_dict(
        {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    )
    return model.to(map_location).eval(), meta
