"""PointNet++ (segmentation variant) giving every input point a unit-norm feature.

Pure PyTorch, batched, CPU or GPU. Shapes use B clouds, N points, S sampled centres,
k neighbours per centre, C channels, d output feature size.

Departures from the reference implementation (Qi et al. 2017), each for a reason:
- Farthest point sampling starts at the point farthest from the cloud centroid, not at
  index 0, and the ball query takes the *nearest* k points within the radius (padded
  with the nearest point), not the first k in storage order. Both make the network
  permutation-equivariant: permuting the input points permutes the output features.
- Grouped offsets are divided by the ball radius, so every level's MLP sees inputs of
  the same scale (as in PointNeXt).
- Normalisation is LayerNorm over channels by default (``norm="layer"``): it does not
  depend on the batch, so a network trained with a few pairs per batch behaves the same
  in train and eval mode. ``norm="batch"`` gives the original BatchNorm.
- Input clouds are normalised per cloud (``normalize_clouds``): centred on the centroid
  and scaled so the farthest point lies ``target_radius`` from it. The default radii
  assume clouds about 1 m across, i.e. ``target_radius = 0.5``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fpsample
import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_save
from scipy.spatial import cKDTree
from torch import Tensor, nn
from torch.nn import functional as F

from dexknot.core.errors import CheckpointError
from dexknot.io.atomic import atomic_write_bytes

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "dexknot.pointnet2.v1"
HEADER_KEY = "dexknot"  # the safetensors metadata entry holding format, config and metadata (JSON)


def _meta(help: str, *, min: float | None = None, max: float | None = None,
          choices: tuple | None = None) -> dict[str, Any]:
    return {"help": help, "min": min, "max": max, "choices": choices}


@dataclass(frozen=True)
class PointNet2Config:
    """Architecture of :class:`PointNet2Encoder`; one entry per set-abstraction level in
    ``sa_npoints``, ``sa_radii``, ``sa_nsamples``, ``sa_mlps`` and one feature-propagation
    MLP per level in ``fp_mlps`` (``fp_mlps[0]`` is the last one, ending on the input points).
    Radii are in normalised cloud units (the cloud's farthest point at ``target_radius``)."""

    feature_dim: int = field(default=512, metadata=_meta("d, per-point output feature size", min=1, max=4096))
    use_color: bool = field(default=False, metadata=_meta("feed per-point RGB (0..1) besides xyz"))
    sa_npoints: tuple[int, ...] = field(default=(1024, 256, 64, 16),
                                        metadata=_meta("centres per set-abstraction level", min=1, max=65536))
    sa_radii: tuple[float, ...] = field(default=(0.1, 0.2, 0.4, 0.8),
                                        metadata=_meta("ball radius per level (normalised units)", min=1e-4, max=10.0))
    sa_nsamples: tuple[int, ...] = field(default=(32, 32, 32, 32),
                                         metadata=_meta("neighbours per centre per level", min=1, max=1024))
    sa_mlps: tuple[tuple[int, ...], ...] = field(
        default=((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512)),
        metadata=_meta("shared MLP widths per level", min=1, max=4096))
    fp_mlps: tuple[tuple[int, ...], ...] = field(
        default=((128, 128, 128), (256, 128), (256, 256), (256, 256)),
        metadata=_meta("feature-propagation MLP widths, fp_mlps[0] ends on the input points", min=1, max=4096))
    head_hidden: int = field(default=256, metadata=_meta("hidden width of the per-point output head", min=1, max=4096))
    norm: str = field(default="layer", metadata=_meta("normalisation layer", choices=("layer", "batch", "none")))
    normalize_input: bool = field(default=True, metadata=_meta("centre and scale every cloud before the network"))
    target_radius: float = field(default=0.5, metadata=_meta("radius of a normalised cloud", min=1e-3, max=100.0))

    def __post_init__(self) -> None:
        n = len(self.sa_npoints)
        lengths = {"sa_radii": len(self.sa_radii), "sa_nsamples": len(self.sa_nsamples),
                   "sa_mlps": len(self.sa_mlps), "fp_mlps": len(self.fp_mlps)}
        bad = {name: length for name, length in lengths.items() if length != n}
        if n < 1 or bad:
            raise ValueError(f"PointNet2Config: sa_npoints has {n} levels (need >= 1) but "
                             + ", ".join(f"{k} has {v}" for k, v in bad.items()))
        for name in ("sa_mlps", "fp_mlps"):
            if any(len(widths) == 0 for widths in getattr(self, name)):
                raise ValueError(f"PointNet2Config.{name}: every level needs at least one width")
        if self.norm not in ("layer", "batch", "none"):
            raise ValueError(f"PointNet2Config.norm: expected one of layer, batch, none, got {self.norm!r}")
        if self.feature_dim < 1 or self.head_hidden < 1:
            raise ValueError("PointNet2Config: feature_dim and head_hidden must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _listify(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> PointNet2Config:
        """Build from plain types (lists become tuples); unknown keys are refused, naming ``source``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{source}: unknown PointNet2Config fields {unknown}; expected a subset of {sorted(names)}")
        return cls(**{k: _tuplify(v) for k, v in data.items()})


def _listify(value: Any) -> Any:
    return [_listify(v) for v in value] if isinstance(value, (tuple, list)) else value


def _tuplify(value: Any) -> Any:
    return tuple(_tuplify(v) for v in value) if isinstance(value, (tuple, list)) else value


def normalize_clouds(xyz: Tensor, target_radius: float) -> tuple[Tensor, Tensor, Tensor]:
    """Centre each cloud on its centroid and scale it so its farthest point lies at ``target_radius``.

    Args:
        xyz: (B, N, 3) points (any unit, e.g. metres).
    Returns:
        normalised (B, N, 3), centre (B, 3) in input units, scale (B,) normalised units per
        input unit; ``normalised = (xyz - centre) * scale``. A cloud of coincident points gets scale 1.
    """
    centre = xyz.mean(dim=1)
    offset = xyz - centre[:, None]
    radius = offset.norm(dim=-1).amax(dim=1)
    scale = torch.where(radius > 0, target_radius / radius.clamp_min(torch.finfo(xyz.dtype).tiny),
                        torch.ones_like(radius))
    return offset * scale[:, None, None], centre, scale


def square_distance(a: Tensor, b: Tensor) -> Tensor:
    """Squared Euclidean distances (B, S, N) between a (B, S, 3) and b (B, N, 3), clamped at 0."""
    d = (a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :] - 2.0 * torch.bmm(a, b.transpose(1, 2))
    return d.clamp_min_(0.0)


def index_points(points: Tensor, idx: Tensor) -> Tensor:
    """Gather points (B, N, C) at idx (B, *I) -> (B, *I, C)."""
    batch = torch.arange(points.shape[0], device=points.device).view(-1, *([1] * (idx.dim() - 1)))
    return points[batch, idx]


# Neighbourhood back-ends: "torch" runs anywhere (vectorised tensor ops); "library" uses
# compiled CPU libraries (fpsample for FPS, scipy's cKDTree for k-NN); "auto" picks
# "library" for CPU tensors and "torch" otherwise. Both are exact and agree except on ties.
BACKENDS = ("auto", "torch", "library")


@torch.no_grad()
def farthest_point_sample(xyz: Tensor, n_samples: int, backend: str = "auto") -> Tensor:
    """Exact farthest point sampling of each cloud of a batch.

    Starts at the point farthest from the centroid (permutation-invariant, unlike index 0).
    ``backend`` (see ``BACKENDS``): "torch" loops over the S samples, each step vectorised
    over points and clouds; "library" calls ``fpsample.fps_sampling`` per cloud (about 5x
    faster on CPU for 4096 -> 1024).
    Args:
        xyz: (B, N, 3). n_samples: S, 1 <= S <= N.
    Returns:
        (B, S) int64 indices into N, distinct when the N points are distinct.
    """
    b, n, _ = xyz.shape
    if not 1 <= n_samples <= n:
        raise ValueError(f"farthest_point_sample: need 1 <= n_samples <= N, got n_samples={n_samples}, N={n}")
    start = (xyz - xyz.mean(dim=1, keepdim=True)).square().sum(-1).argmax(dim=1)
    if _use_cpu_library(backend, xyz.device):
        points = xyz.detach().to("cpu", torch.float32).numpy()
        starts = start.tolist()
        picked = [fpsample.fps_sampling(points[i], n_samples, start_idx=starts[i]).astype(np.int64) for i in range(b)]
        return torch.from_numpy(np.stack(picked)).to(xyz.device)
    batch = torch.arange(b, device=xyz.device)
    farthest = start
    min_dist = torch.full((b, n), math.inf, device=xyz.device, dtype=xyz.dtype)
    out = torch.empty(b, n_samples, dtype=torch.long, device=xyz.device)
    for s in range(n_samples):
        out[:, s] = farthest
        # Explicit differences (not the bmm expansion): each pair's distance is then computed
        # from the same numbers whatever the point order, which keeps the sample order-independent.
        torch.minimum(min_dist, (xyz - xyz[batch, farthest][:, None]).square().sum(-1), out=min_dist)
        farthest = min_dist.argmax(dim=1)
    return out


def _use_cpu_library(backend: str, device: torch.device) -> bool:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return backend != "torch" and (backend != "auto" or device.type == "cpu")


@torch.no_grad()
def knn(points: Tensor, queries: Tensor, k: int, backend: str = "auto") -> tuple[Tensor, Tensor]:
    """The k nearest points of each query, nearest first (exact).

    ``backend`` (see ``BACKENDS``): "torch" builds a (B, S, N) distance matrix and takes its
    top-k; "library" queries a ``scipy.spatial.cKDTree`` per cloud (several times faster on CPU).
    Args:
        points: (B, N, 3); queries: (B, S, 3); 1 <= k <= N.
    Returns:
        squared distances (B, S, k) computed in torch from the chosen points, indices (B, S, k) int64.
    """
    n = points.shape[1]
    if not 1 <= k <= n:
        raise ValueError(f"knn: need 1 <= k <= N, got k={k}, N={n}")
    if _use_cpu_library(backend, points.device):
        pts = points.detach().to("cpu", torch.float32).numpy()
        qs = queries.detach().to("cpu", torch.float32).numpy()
        found = [cKDTree(pts[i]).query(qs[i], k=k)[1].reshape(qs.shape[1], k) for i in range(len(pts))]
        idx = torch.from_numpy(np.stack(found).astype(np.int64)).to(points.device)
    else:
        idx = square_distance(queries, points).topk(k, dim=-1, largest=False, sorted=True)[1]
    dist = (index_points(points, idx) - queries[:, :, None]).square().sum(-1)
    return dist, idx


@torch.no_grad()
def ball_query(xyz: Tensor, centres: Tensor, radius: float, n_neighbors: int, backend: str = "auto") -> Tensor:
    """The ``n_neighbors`` nearest points of each centre within ``radius``, nearest first.

    Slots beyond the points inside the ball repeat the nearest point (the common convention
    of padding with the first member). Unlike the CUDA reference, which takes the first
    points in storage order, this is independent of the point order.
    Args:
        xyz: (B, N, 3); centres: (B, S, 3); radius in the units of xyz; backend as :func:`knn`.
    Returns:
        (B, S, n_neighbors) int64 indices into N.
    """
    n = xyz.shape[1]
    k = min(n_neighbors, n)
    dist, idx = knn(xyz, centres, k, backend)
    idx = torch.where(dist > radius * radius, idx[..., :1], idx)
    if k < n_neighbors:
        idx = torch.cat([idx, idx[..., :1].expand(*idx.shape[:-1], n_neighbors - k)], dim=-1)
    return idx


def three_nn_interpolate(xyz_fine: Tensor, xyz_coarse: Tensor, feat_coarse: Tensor, eps: float = 1e-8,
                         backend: str = "auto") -> Tensor:
    """Inverse-squared-distance interpolation from the 3 nearest coarse points.

    Args:
        xyz_fine: (B, N, 3); xyz_coarse: (B, S, 3); feat_coarse: (B, S, C); backend as :func:`knn`.
    Returns:
        (B, N, C). With S == 1 every fine point gets the single coarse feature.
    """
    if xyz_coarse.shape[1] == 1:
        return feat_coarse.expand(-1, xyz_fine.shape[1], -1)
    dist, idx = knn(xyz_coarse, xyz_fine, min(3, xyz_coarse.shape[1]), backend)
    weight = 1.0 / (dist + eps)
    weight = weight / weight.sum(dim=-1, keepdim=True)
    return (index_points(feat_coarse, idx) * weight[..., None]).sum(dim=-2)


class ChannelNorm(nn.Module):
    """Normalisation over the last (channel) axis of a channels-last tensor of any rank."""

    def __init__(self, channels: int, kind: str) -> None:
        super().__init__()
        self.kind = kind
        if kind == "layer":
            self.norm: nn.Module = nn.LayerNorm(channels)
        elif kind == "batch":
            self.norm = nn.BatchNorm1d(channels)
        else:
            self.norm = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        if self.kind == "batch":
            return self.norm(x.reshape(-1, x.shape[-1])).view_as(x)
        return self.norm(x)


def shared_mlp(in_channels: int, widths: tuple[int, ...], norm: str) -> nn.Sequential:
    """Per-point Linear -> norm -> ReLU layers on channels-last tensors."""
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(in_channels, width, bias=norm == "none"), ChannelNorm(width, norm), nn.ReLU(inplace=True)]
        in_channels = width
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """FPS centres, ball-query groups, shared MLP on (offset / radius, features), max-pool.

    The first MLP layer is linear, so it is applied per point before grouping:
    W [(x_j - c) / r; f_j] = (W_x x_j / r + W_f f_j) - W_x c / r. This computes it for N
    points instead of S * k grouped copies (the same result, several times cheaper).
    """

    def __init__(self, npoint: int, radius: float, nsample: int, in_channels: int, widths: tuple[int, ...],
                 norm: str) -> None:
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.first = nn.Linear(in_channels + 3, widths[0], bias=norm == "none")
        self.first_act = nn.Sequential(ChannelNorm(widths[0], norm), nn.ReLU(inplace=True))
        self.mlp = shared_mlp(widths[0], widths[1:], norm)

    def forward(self, xyz: Tensor, features: Tensor | None, backend: str = "auto") -> tuple[Tensor, Tensor]:
        """xyz (B, N, 3), features (B, N, C) or None -> centres (B, S, 3), features (B, S, C_out)."""
        npoint = min(self.npoint, xyz.shape[1])
        centres = index_points(xyz, farthest_point_sample(xyz, npoint, backend))
        idx = ball_query(xyz, centres, self.radius, self.nsample, backend)
        w_xyz = self.first.weight[:, :3] / self.radius
        per_point = F.linear(xyz, w_xyz, self.first.bias)
        if features is not None:
            per_point = per_point + F.linear(features, self.first.weight[:, 3:])
        grouped = index_points(per_point, idx) - F.linear(centres, w_xyz)[:, :, None]
        return centres, self.mlp(self.first_act(grouped)).amax(dim=2)


class FeaturePropagation(nn.Module):
    """Interpolate coarse features onto finer points, concatenate the skip features, shared MLP."""

    def __init__(self, in_channels: int, widths: tuple[int, ...], norm: str) -> None:
        super().__init__()
        self.mlp = shared_mlp(in_channels, widths, norm)

    def forward(self, xyz_fine: Tensor, xyz_coarse: Tensor, feat_fine: Tensor | None, feat_coarse: Tensor,
                backend: str = "auto") -> Tensor:
        x = three_nn_interpolate(xyz_fine, xyz_coarse, feat_coarse, backend=backend)
        if feat_fine is not None:
            x = torch.cat([x, feat_fine], dim=-1)
        return self.mlp(x)


class PointNet2Encoder(nn.Module):
    """Per-point unit features F(p) of a batch of clouds.

    ``forward(xyz (B, N, 3), color (B, N, 3) | None) -> (B, N, feature_dim)``, L2-normalised
    along the last axis. The level-0 skip features are the normalised xyz (plus colour).
    ``backend`` picks the sampling / neighbour search implementation (see ``BACKENDS``); it
    changes speed, not results, and is not part of the architecture.
    """

    def __init__(self, config: PointNet2Config, backend: str = "auto") -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"PointNet2Encoder: backend must be one of {BACKENDS}, got {backend!r}")
        self.config = config
        self.backend = backend
        c = config
        in0 = 3 + (3 if c.use_color else 0)
        self.sa = nn.ModuleList()
        channels = [in0]
        prev = in0
        for npoint, radius, nsample, widths in zip(c.sa_npoints, c.sa_radii, c.sa_nsamples, c.sa_mlps, strict=True):
            self.sa.append(SetAbstraction(npoint, radius, nsample, prev, widths, c.norm))
            prev = widths[-1]
            channels.append(prev)
        # fp_mlps[i] produces the features of level i from level i + 1; built top-down.
        self.fp = nn.ModuleList([nn.Module() for _ in c.fp_mlps])
        coarse = channels[-1]
        for level in reversed(range(len(c.fp_mlps))):
            self.fp[level] = FeaturePropagation(coarse + channels[level], c.fp_mlps[level], c.norm)
            coarse = c.fp_mlps[level][-1]
        self.head = nn.Sequential(shared_mlp(coarse, (c.head_hidden,), c.norm), nn.Linear(c.head_hidden, c.feature_dim))

    def forward(self, xyz: Tensor, color: Tensor | None = None) -> Tensor:
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"PointNet2Encoder: xyz must be (B, N, 3), got {tuple(xyz.shape)}")
        if self.config.use_color != (color is not None):
            raise ValueError(f"PointNet2Encoder: config.use_color={self.config.use_color} but color "
                             f"{'was not' if color is None else 'was'} given")
        if color is not None and color.shape != xyz.shape:
            raise ValueError(f"PointNet2Encoder: color must be (B, N, 3) like xyz {tuple(xyz.shape)}, "
                             f"got {tuple(color.shape)}")
        if self.config.normalize_input:
            xyz = normalize_clouds(xyz, self.config.target_radius)[0]
        feats0 = xyz if color is None else torch.cat([xyz, color], dim=-1)
        xyzs, feats = [xyz], [feats0]
        for sa in self.sa:
            new_xyz, new_feat = sa(xyzs[-1], feats[-1], self.backend)
            xyzs.append(new_xyz)
            feats.append(new_feat)
        x = feats[-1]
        for level in reversed(range(len(self.fp))):
            x = self.fp[level](xyzs[level], xyzs[level + 1], feats[level], x, self.backend)
        return F.normalize(self.head(x), dim=-1)


# --- checkpoints -----------------------------------------------------------------------


def _config_mismatch(expected: PointNet2Config, found: PointNet2Config) -> list[str]:
    return [f"{f.name}: checkpoint has {getattr(found, f.name)!r}, expected {getattr(expected, f.name)!r}"
            for f in dataclasses.fields(PointNet2Config) if getattr(found, f.name) != getattr(expected, f.name)]


def save_encoder(path: str | Path, encoder: PointNet2Encoder, metadata: dict[str, Any] | None = None) -> Path:
    """Write the encoder's weights and config to a safetensors file, atomically.

    ``metadata`` (JSON-serialisable) is stored beside the config, e.g. the training params.
    """
    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    # One metadata entry: safetensors keeps its metadata in a hash map whose order varies
    # between runs, so several entries would make the file bytes differ for equal content.
    header = {HEADER_KEY: json.dumps({"format": CHECKPOINT_FORMAT, "config": encoder.config.to_dict(),
                                      "metadata": metadata or {}}, sort_keys=True)}
    atomic_write_bytes(path, safetensors_save(tensors, metadata=header))
    return path


def read_checkpoint(path: str | Path) -> tuple[PointNet2Config, dict[str, Tensor], dict[str, Any]]:
    """(config, state_dict, metadata) of a checkpoint written by :func:`save_encoder`; no code is executed."""
    path = Path(path)
    try:
        data = path.read_bytes()
        tensors = safetensors_load(data)
        header_len = int.from_bytes(data[:8], "little")
        stored = (json.loads(data[8:8 + header_len]).get("__metadata__") or {}).get(HEADER_KEY)
        header = json.loads(stored) if stored else {}
    except (OSError, SafetensorError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({exc})") from exc
    if not isinstance(header, dict) or header.get("format") != CHECKPOINT_FORMAT:
        found = header.get("format") if isinstance(header, dict) else None
        raise CheckpointError(f"{path}: field 'format' is {found!r}, expected {CHECKPOINT_FORMAT!r}")
    try:
        config = PointNet2Config.from_dict(header["config"], source=f"{path}: config")
        metadata = dict(header.get("metadata") or {})
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: field 'config' is not a valid PointNet2Config ({exc})") from exc
    return config, tensors, metadata


def load_encoder(path: str | Path, expected_config: PointNet2Config | None = None,
                 map_location: str | torch.device = "cpu") -> PointNet2Encoder:
    """Build the encoder stored in ``path`` (in eval mode).

    Raises :class:`CheckpointError` naming every differing field when ``expected_config`` is
    given and the checkpoint's architecture differs, and naming missing, unexpected or
    wrongly shaped tensors when the weights do not match the stored config.
    """
    config, tensors, _ = read_checkpoint(path)
    if expected_config is not None:
        mismatch = _config_mismatch(expected_config, config)
        if mismatch:
            raise CheckpointError(f"{path}: architecture mismatch: " + "; ".join(mismatch))
    encoder = PointNet2Encoder(config)
    load_state(encoder, tensors, source=str(path))
    return encoder.to(map_location).eval()


def load_state(encoder: PointNet2Encoder, tensors: dict[str, Tensor], source: str) -> None:
    """Load a state dict strictly; raise :class:`CheckpointError` naming the mismatching tensors."""
    own = encoder.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    shapes = [f"{k}: checkpoint {tuple(tensors[k].shape)}, model {tuple(own[k].shape)}"
              for k in sorted(set(own) & set(tensors)) if tensors[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing tensors {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected tensors {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:5]))
        raise CheckpointError(f"{source}: weights do not fit the architecture: " + ", ".join(parts))
    encoder.load_state_dict(tensors, strict=True)


def load_encoder_weights(encoder: PointNet2Encoder, path: str | Path) -> None:
    """Load the weights of ``path`` into an existing encoder; its config must equal the checkpoint's."""
    config, tensors, _ = read_checkpoint(path)
    mismatch = _config_mismatch(encoder.config, config)
    if mismatch:
        raise CheckpointError(f"{path}: architecture mismatch: " + "; ".join(mismatch))
    load_state(encoder, tensors, source=str(path))
