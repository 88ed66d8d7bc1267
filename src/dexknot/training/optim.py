"""AdamW as both training stages use it: torch's fused kernel wherever torch has one.

The fused kernel does the whole update of every parameter in one pass; the default on CPU
is a per-tensor Python loop. Same update rule (decoupled weight decay, bias correction),
equal to the loop within float32 rounding (``tests/training/test_optim.py``). Measured on
the 108-tensor, 10.4 M-parameter DexKnot DiT, one core of the shared 2-core machine: the
step took 34 ms as the loop inside the Lightning fit at batch 32 (66 ms timed alone), 11 ms
fused, of a 430 ms training step. No knob: nothing is traded for the speed.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

# Device types with a fused AdamW kernel in torch >= 2.4 (CPU since 2.4, CUDA since 2.0).
FUSED_DEVICES = frozenset({"cpu", "cuda"})


def adamw(params: Iterable[torch.nn.Parameter], **kwargs: float | tuple[float, float]) -> torch.optim.AdamW:
    """``torch.optim.AdamW(params, **kwargs)``, fused when every parameter is a float tensor on a fused device.

    Call it after the module is on its device (Lightning's ``configure_optimizers`` is).
    Other devices (MPS, XPU) get torch's default implementation.
    """
    params = list(params)
    fused = bool(params) and all(p.device.type in FUSED_DEVICES and p.dtype.is_floating_point for p in params)
    return torch.optim.AdamW(params, fused=fused or None, **kwargs)
