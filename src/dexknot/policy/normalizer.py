"""Min/max normalisation to [-1, 1] that lives inside the policy module.

The statistics are registered buffers, so a policy's ``state_dict`` (and hence its
safetensors checkpoint) carries them and a loaded policy needs no side file.

Per dimension ``x_n = (x - centre) / half_range`` with ``centre = (max + min) / 2`` and
``half_range = (max - min) / 2``. A dimension whose range is below ``eps`` (a joint
that never moved in the demonstrations, a padded coordinate) is only centred: dividing
by a tiny range would blow sensor noise up to huge normalised values.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from dexknot.core.errors import DexKnotError


class NormalizerError(DexKnotError, ValueError):
    """Statistics or inputs that do not fit a normaliser."""


class RangeNormalizer(nn.Module):
    """Normalise tensors of shape ``(..., *feature_shape)`` per feature dimension.

    Args:
        feature_shape: shape of the statistics, broadcast against the trailing
            dimensions of the inputs, e.g. ``(26,)`` for joint angles, ``(10, 3)``
            for keypoints (per keypoint and axis), ``(3,)`` for point clouds (per
            axis, shared by all points), ``(3, 1, 1)`` for images (per channel).
        eps: ranges below this are treated as constant (input units).
        name: field name used in error messages.

    Until :meth:`set_stats` is called the normaliser is the identity
    (min = -1, max = 1).
    """

    def __init__(self, feature_shape: Sequence[int], eps: float = 1e-4, name: str = "field") -> None:
        super().__init__()
        if eps <= 0:
            raise NormalizerError(f"normaliser {name!r}: eps must be > 0, got {eps}")
        self.name = name
        self.eps = float(eps)
        self.feature_shape = tuple(int(s) for s in feature_shape)
        self.register_buffer("min", -torch.ones(self.feature_shape))
        self.register_buffer("max", torch.ones(self.feature_shape))

    def set_stats(self, min: torch.Tensor | np.ndarray, max: torch.Tensor | np.ndarray) -> None:
        """Set the per-dimension minimum and maximum, both of shape ``feature_shape``."""
        low = torch.as_tensor(np.asarray(min, dtype=np.float32))
        high = torch.as_tensor(np.asarray(max, dtype=np.float32))
        for label, value in (("min", low), ("max", high)):
            if tuple(value.shape) != self.feature_shape:
                raise NormalizerError(f"normaliser {self.name!r}: {label} has shape {tuple(value.shape)}, "
                                      f"expected {self.feature_shape}")
            if not torch.isfinite(value).all():
                raise NormalizerError(f"normaliser {self.name!r}: {label} has non-finite values")
        if (high < low).any():
            raise NormalizerError(f"normaliser {self.name!r}: max < min in some dimension")
        self.min.copy_(low)
        self.max.copy_(high)

    def fit(self, data: torch.Tensor | np.ndarray) -> None:
        """Set the statistics from data of shape ``(..., *feature_shape)`` (min/max over the leading dims)."""
        data = torch.as_tensor(np.asarray(data, dtype=np.float32))
        self._check_input(data)
        # Reduce every dimension except those the statistics vary over (a stats
        # dimension of size 1 is broadcast, so it is reduced too).
        n_lead = data.ndim - len(self.feature_shape)
        reduce = list(range(n_lead)) + [n_lead + i for i, s in enumerate(self.feature_shape) if s == 1]
        low = data.amin(dim=reduce, keepdim=True).reshape(self.feature_shape)
        high = data.amax(dim=reduce, keepdim=True).reshape(self.feature_shape)
        self.set_stats(low, high)

    def _check_input(self, x: torch.Tensor) -> None:
        n = len(self.feature_shape)
        tail = tuple(x.shape[x.ndim - n:]) if x.ndim >= n else None
        ok = tail is not None and all(s == 1 or s == t for s, t in zip(self.feature_shape, tail, strict=True))
        if not ok:
            raise NormalizerError(f"normaliser {self.name!r}: input of shape {tuple(x.shape)} does not end in "
                                  f"{self.feature_shape}")

    def _centre_and_scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        centre = (self.max + self.min) / 2
        half_range = (self.max - self.min) / 2
        constant = (self.max - self.min) < self.eps
        scale = torch.where(constant, torch.ones_like(half_range), half_range)
        return centre, scale

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``(..., *feature_shape)`` from input units to about [-1, 1]."""
        self._check_input(x)
        centre, scale = self._centre_and_scale()
        return (x - centre.to(x.dtype)) / scale.to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize`."""
        self._check_input(x)
        centre, scale = self._centre_and_scale()
        return x * scale.to(x.dtype) + centre.to(x.dtype)

    def stats(self) -> dict[str, list]:
        """The statistics as nested lists (JSON-ready)."""
        return {"min": self.min.tolist(), "max": self.max.tolist()}

    def extra_repr(self) -> str:
        return f"name={self.name!r}, feature_shape={self.feature_shape}, eps={self.eps}"


class PolicyNormalizer(nn.Module):
    """One :class:`RangeNormalizer` per field (``action``, ``state``, the observation field).

    Args:
        feature_shapes: field name -> statistics shape.
        eps: constant-dimension threshold shared by all fields.
        fixed: field name -> ``(min, max)`` scalars for fields whose range is known
            a priori and must not be fitted (images: 0..255).
    """

    def __init__(self, feature_shapes: Mapping[str, Sequence[int]], eps: float = 1e-4,
                 fixed: Mapping[str, tuple[float, float]] | None = None) -> None:
        super().__init__()
        self.fields = nn.ModuleDict({name: RangeNormalizer(shape, eps, name) for name, shape in feature_shapes.items()})
        self.fixed = dict(fixed or {})
        for name, (low, high) in self.fixed.items():
            shape = self.fields[name].feature_shape
            self.fields[name].set_stats(np.full(shape, low, np.float32), np.full(shape, high, np.float32))

    def __getitem__(self, name: str) -> RangeNormalizer:
        if name not in self.fields:
            raise NormalizerError(f"no normaliser for field {name!r}; have {sorted(self.fields)}")
        return self.fields[name]

    def set_stats(self, stats: Mapping[str, Mapping[str, np.ndarray | torch.Tensor | list]]) -> None:
        """Set ``{field: {"min": ..., "max": ...}}``; every non-fixed field must be given."""
        missing = [name for name in self.fields if name not in stats and name not in self.fixed]
        if missing:
            raise NormalizerError(f"normaliser stats: missing fields {missing}; got {sorted(stats)}")
        for name, value in stats.items():
            if name in self.fixed:
                continue
            if not {"min", "max"} <= set(value):
                raise NormalizerError(f"normaliser stats[{name!r}]: expected keys 'min' and 'max', got {sorted(value)}")
            self[name].set_stats(np.asarray(value["min"]), np.asarray(value["max"]))

    def fit(self, data: Mapping[str, torch.Tensor | np.ndarray]) -> None:
        """Fit every non-fixed field from ``{field: (..., *feature_shape)}`` data."""
        missing = [name for name in self.fields if name not in data and name not in self.fixed]
        if missing:
            raise NormalizerError(f"normaliser fit: missing fields {missing}; got {sorted(data)}")
        for name in self.fields:
            if name not in self.fixed:
                self[name].fit(data[name])

    def stats(self) -> dict[str, dict[str, list]]:
        """``{field: {"min": [...], "max": [...]}}`` (JSON-ready)."""
        return {name: norm.stats() for name, norm in self.fields.items()}
