"""Exponential moving average of a model's weights, with diffusion_policy's warm-up.

The decay after ``k`` optimiser steps (diffusion_policy ``EMAModel.get_decay``):

    step  = max(0, k - update_after_step - 1)
    decay = 0                                            if step == 0
    decay = clip(1 - (1 + step / inv_gamma) ** -power, min_decay, max_decay)  otherwise

so early averages follow the weights closely (decay 0 copies them) and the horizon
grows as training goes on. With ``power = 0.75`` the decay reaches 0.999 at about
10k steps and 0.9999 at about 215k steps.

The average is a full copy of the module (``averaged``), so evaluation and export
use it directly. Floating-point parameters are averaged; buffers (normaliser
statistics, joint limits) are copied, since they are not trained.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn


@dataclass(frozen=True)
class EmaConfig:
    """EMA knobs (params.yaml ``train_policy.ema``)."""

    enabled: bool = True
    power: float = 0.75
    inv_gamma: float = 1.0
    min_decay: float = 0.0
    max_decay: float = 0.9999
    update_after_step: int = 0

    def __post_init__(self) -> None:
        if self.power <= 0:
            raise ValueError(f"ema.power: expected > 0, got {self.power}")
        if self.inv_gamma <= 0:
            raise ValueError(f"ema.inv_gamma: expected > 0, got {self.inv_gamma}")
        if not 0.0 <= self.min_decay <= self.max_decay <= 1.0:
            raise ValueError(f"ema.min_decay/max_decay: expected 0 <= min <= max <= 1, "
                             f"got {self.min_decay}, {self.max_decay}")
        if self.update_after_step < 0:
            raise ValueError(f"ema.update_after_step: expected >= 0, got {self.update_after_step}")


def ema_decay(optimization_step: int, config: EmaConfig) -> float:
    """The decay used for the update after ``optimization_step`` previous updates (see module doc)."""
    step = max(0, optimization_step - config.update_after_step - 1)
    if step <= 0:
        return 0.0
    value = 1.0 - (1.0 + step / config.inv_gamma) ** -config.power
    return max(config.min_decay, min(value, config.max_decay))


class EMA(nn.Module):
    """Holds ``averaged``, a frozen copy of ``model`` updated by :meth:`update`.

    Args:
        model: the trained module (its current weights seed the average).
        config: decay schedule.
    """

    def __init__(self, model: nn.Module, config: EmaConfig) -> None:
        super().__init__()
        self.config = config
        self.averaged = copy.deepcopy(model)
        self.averaged.eval()
        self.averaged.requires_grad_(False)
        self.register_buffer("optimization_step", torch.zeros((), dtype=torch.long))
        self.register_buffer("decay", torch.zeros((), dtype=torch.float64))
        self._step: int | None = None  # Python mirror of ``optimization_step``; None: read it at the next update

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        """Blend ``model``'s weights into the average; returns the decay used.

        ``average = decay * average + (1 - decay) * weight`` for every floating-point
        parameter, as one ``torch._foreach_lerp_`` over all parameters of a dtype: one pass
        over the weights instead of ``mul_`` then ``add_`` per tensor, equal to that within
        float32 rounding (decay 0 copies exactly). The update is memory-bound: on one CPU
        core the 10.4 M-parameter DiT's took 6.5 ms as the per-tensor pair, 4.4 ms as the
        lerp; on CUDA the foreach call is one multi-tensor kernel instead of 216 launches.
        Buffers are copied.
        """
        if self._step is None:
            # Read once (after construction or a load): ``int()`` of a GPU buffer would sync every step.
            self._step = int(self.optimization_step)
        decay = ema_decay(self._step, self.config)
        averaged = dict(self.averaged.named_parameters())
        blended: dict[tuple[torch.dtype, torch.dtype], tuple[list[torch.Tensor], list[torch.Tensor]]] = {}
        copied: tuple[list[torch.Tensor], list[torch.Tensor]] = ([], [])
        for name, param in model.named_parameters():
            target = averaged[name]
            if param.dtype.is_floating_point and target.dtype.is_floating_point:
                targets, sources = blended.setdefault((target.dtype, param.dtype), ([], []))
                targets.append(target)
                sources.append(param.detach())
            else:
                copied[0].append(target)
                copied[1].append(param.detach())
        for (target_dtype, source_dtype), (targets, sources) in blended.items():
            if source_dtype != target_dtype:
                sources = [source.to(target_dtype) for source in sources]
            torch._foreach_lerp_(targets, sources, 1.0 - decay)
        averaged_buffers = dict(self.averaged.named_buffers())
        for name, buffer in model.named_buffers():
            copied[0].append(averaged_buffers[name])
            copied[1].append(buffer)
        if copied[0]:
            torch._foreach_copy_(copied[0], copied[1])
        self.decay.fill_(decay)
        self.optimization_step += 1
        self._step += 1
        return decay

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        # A loaded (resumed) ``optimization_step`` replaces the cached Python count.
        super()._load_from_state_dict(*args, **kwargs)
        self._step = None

    def train(self, mode: bool = True) -> EMA:
        # The average is always in eval mode (no dropout), whatever the parent does.
        super().train(mode)
        self.averaged.eval()
        return self
