"""Fast DDIM sampling for the DiT and U-Net heads: the reference math, with the invariant work hoisted.

The reference loop (``DiffusionPolicy.predict_action_chunk(..., reference=True)``) calls the
head's ``forward`` at every denoising step. Much of that work does not change between steps:

- per schedule (timesteps and weights): the timestep embedding, the time MLP and, for the DiT,
  every block's adaLN-Zero shifts, scales and gates (a 2304 x 256 GEMV per block per step in the
  reference); for the U-Net, the timestep half of every FiLM layer;
- per re-plan (one observation): the DiT's cross-attention keys and values of the observation
  tokens, folded through the query and output projections (:meth:`FastDiT.observe`), and the
  observation half of every U-Net FiLM layer;
- per weights: the layout. Linear weights are stored transposed and contiguous, ``(in, out)``,
  so each projection is one ``addmm`` without a transposed operand; the DiT's LayerNorm and
  adaLN modulation ``LN(x) * (1 + scale) + shift`` become one ``layer_norm`` with that weight and
  bias (the modulation does not depend on the sample, so it is the same for every batch row);
  ``x + gate * branch`` is one ``addcmul``; the U-Net's convolutions are one GEMM over unfolded
  windows each (:func:`_conv1d_gemm`).

Each step then runs functional ops on precomputed tensors in a plain Python loop. ``trace=True``
traces the whole K-step loop once per (weights, schedule, input shapes) with ``torch.jit.trace``,
which removes the Python dispatch between the ~1300 small ops of a DDIM-10 re-plan (measured on
the loaded development machine: 12.5 -> 7.5 ms per re-plan at a tiny width, 62 -> 53 ms CPU at the
paper's size), but it is off by default: each trace costs one to several seconds (the policy tests
went from 9 s to 7 min, every new batch size, step count or weight update re-traces) and its
results differ from the untraced loop by float32 rounding (4e-6), not bitwise. ``torch.compile``
was not used: its CPU backend compiles C++ per process and shape, longer still.

The results equal the reference to float32 rounding (reassociated sums; tests/policy/test_fast_inference.py
holds them within 1e-5 on random weights and inputs). The DDIM update is diffusers' ``DDIMScheduler.step``
(``eta = 0``) with its per-step coefficients computed once by the same expressions, so it is bitwise the same.

The caches belong to the weights they were computed from: :class:`FastSampler` keys them on every
parameter's identity, version counter (bumped by each in-place update: optimiser steps, EMA,
``load_state_dict``), storage, dtype and device, and rebuilds them when any of these changes.
Inference only: eval mode (no dropout) and no autograd.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler
from torch import nn

from dexknot.policy.dit import DiT, timestep_embedding
from dexknot.policy.unet1d import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock


@dataclass(frozen=True)
class DDIMPlan:
    """Per-step coefficients of diffusers' DDIM update (``eta = 0``); each list has one 0-d tensor per step.

    ``timesteps`` (K,) int64, highest first; ``sqrt_alpha``/``sqrt_beta``: sqrt of alpha_bar_t and
    1 - alpha_bar_t; ``sqrt_alpha_prev``/``direction``: sqrt of alpha_bar_prev and of
    1 - alpha_bar_prev - sigma_t^2 (sigma_t = 0).
    """

    timesteps: torch.Tensor
    sqrt_alpha: list[torch.Tensor]
    sqrt_beta: list[torch.Tensor]
    sqrt_alpha_prev: list[torch.Tensor]
    direction: list[torch.Tensor]
    prediction_type: str
    clip_range: float | None

    def step(self, index: int, model_output: torch.Tensor, sample: torch.Tensor) -> torch.Tensor:
        """``DDIMScheduler.step(model_output, timesteps[index], sample).prev_sample``, same expressions, same order."""
        if self.prediction_type == "epsilon":
            original = (sample - self.sqrt_beta[index] * model_output) / self.sqrt_alpha[index]
            epsilon = model_output
        else:
            original = model_output
            epsilon = (sample - self.sqrt_alpha[index] * original) / self.sqrt_beta[index]
        if self.clip_range is not None:
            original = original.clamp(-self.clip_range, self.clip_range)
        return self.sqrt_alpha_prev[index] * original + self.direction[index] * epsilon


def ddim_plan(scheduler: DDIMScheduler, num_inference_steps: int, device: torch.device) -> DDIMPlan:
    """The coefficients ``scheduler.step`` would compute for ``num_inference_steps`` steps (sets its timesteps)."""
    config = scheduler.config
    if config.thresholding or config.prediction_type not in ("epsilon", "sample"):
        raise ValueError(f"fast DDIM: supports prediction_type epsilon/sample without thresholding, "
                         f"got {config.prediction_type!r}, thresholding={config.thresholding}")
    scheduler.set_timesteps(num_inference_steps, device=device)
    alphas = scheduler.alphas_cumprod.to(device)
    final = scheduler.final_alpha_cumprod.to(device)
    stride = config.num_train_timesteps // scheduler.num_inference_steps
    coefficients: dict[str, list[torch.Tensor]] = {"sqrt_alpha": [], "sqrt_beta": [], "sqrt_alpha_prev": [],
                                                   "direction": []}
    for t in scheduler.timesteps:
        prev = t - stride
        alpha = alphas[t]
        alpha_prev = alphas[prev] if prev >= 0 else final
        coefficients["sqrt_alpha"].append(alpha ** 0.5)
        coefficients["sqrt_beta"].append((1 - alpha) ** 0.5)
        coefficients["sqrt_alpha_prev"].append(alpha_prev ** 0.5)
        coefficients["direction"].append((1 - alpha_prev) ** 0.5)  # minus sigma^2 = 0 exactly
    return DDIMPlan(timesteps=scheduler.timesteps.clone(), prediction_type=config.prediction_type,
                    clip_range=float(config.clip_sample_range) if config.clip_sample else None, **coefficients)


def _transposed(linear: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
    """``(bias (out,), weight.T contiguous (in, out))`` for ``torch.addmm(bias, x, weight_t)``."""
    return linear.bias.detach(), linear.weight.detach().t().contiguous()


class FastDiT:
    """A DiT's weights in inference layout plus its per-timestep conditioning for one schedule.

    Args:
        net: the DiT (read, not modified).
        timesteps: (K,) the schedule's timesteps.
    """

    def __init__(self, net: DiT, timesteps: torch.Tensor) -> None:
        first_attn = net.blocks[0].self_attn if len(net.blocks) else None
        self.d_model = d = net.d_model
        self.n_heads = first_attn.num_heads if first_attn is not None else 1
        self.horizon = net.horizon
        self.action_dim = net.action_dim
        self.n_cond_tokens = net.n_cond_tokens
        self.action_in = _transposed(net.action_in)
        # action_in(sample) + action_pos: the positional embedding joins the bias
        self.action_bias = (net.action_in.bias.detach() + net.action_pos.detach()[0]).contiguous()  # (H, D)
        self.cond_pos = net.cond_pos.detach()
        self.cond_norm = (net.cond_norm.weight.detach(), net.cond_norm.bias.detach(), net.cond_norm.eps)
        self.eps = net.final_norm.eps
        self.blocks = []
        kv_weights, kv_biases = [], []
        for block in net.blocks:
            cross_w, cross_b = block.cross_attn.in_proj_weight.detach(), block.cross_attn.in_proj_bias.detach()
            kv_weights.append(cross_w[d:])
            kv_biases.append(cross_b[d:])
            self.blocks.append({
                "eps": (block.norm1.eps, block.norm2.eps, block.norm3.eps),
                "self_in": (block.self_attn.in_proj_bias.detach(),
                            block.self_attn.in_proj_weight.detach().t().contiguous()),
                "self_out": _transposed(block.self_attn.out_proj),
                "cross_q": (cross_b[:d], cross_w[:d].t().contiguous()),
                "cross_out": _transposed(block.cross_attn.out_proj),
                "fc1": _transposed(block.mlp[0]),
                "fc2": _transposed(block.mlp[3]),
            })
        # every block's cross-attention K and V from one GEMM: (D, n_layers * 2D)
        self.kv = (torch.cat(kv_biases), torch.cat(kv_weights).t().contiguous()) if kv_weights else None
        self.action_out = _transposed(net.action_out)
        self.steps = self._conditioning(net, timesteps)

    @staticmethod
    def _conditioning(net: DiT, timesteps: torch.Tensor) -> list[dict]:
        """Per step: each block's (LN weight = 1 + scale, LN bias = shift, gate) x 3, and the final (1 + scale, shift)."""
        c = net.time_mlp(timestep_embedding(timesteps.reshape(-1), net.d_model).to(net.action_in.weight.dtype))
        per_block = [block.ada_ln(c).chunk(9, dim=-1) for block in net.blocks]
        final_shift, final_scale = net.final_ada_ln(c).chunk(2, dim=-1)
        steps = []
        for k in range(len(timesteps)):
            blocks = []
            for chunks in per_block:
                shift1, scale1, gate1, shift2, scale2, gate2, shift3, scale3, gate3 = (x[k] for x in chunks)
                blocks.append(((1 + scale1).contiguous(), shift1.contiguous(), gate1.contiguous(),
                               (1 + scale2).contiguous(), shift2.contiguous(), gate2.contiguous(),
                               (1 + scale3).contiguous(), shift3.contiguous(), gate3.contiguous()))
            steps.append({"blocks": blocks, "final": ((1 + final_scale[k]).contiguous(), final_shift[k].contiguous())})
        return steps

    def observe(self, cond: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Observation tokens ``(B, S, D)`` -> per block the cross-attention folded into the observation.

        With S keys per head, ``softmax(q K^T / sqrt(d_h)) V W_o^T`` only needs, per head h and token s,
        the key mapped back through the query projection, ``W_q,h^T k_hs / sqrt(d_h)`` (D,), its bias
        ``b_q,h . k_hs / sqrt(d_h)``, and the value mapped through the output projection,
        ``W_o,h v_hs`` (D,): the scores are then ``y @ keys + bias`` and the output ``p @ values + b_o``,
        two GEMMs of width ``heads * S`` in place of two D x D projections and an attention per step.
        Returns per block ``(keys (B, D, heads S), bias (B, 1, heads S), values (B, heads S, D))``.
        """
        b, s, d = cond.shape
        if (s, d) != (self.n_cond_tokens, self.d_model):
            raise ValueError(f"DiT cond: shape {tuple(cond.shape)}, expected (B, {self.n_cond_tokens}, {self.d_model})")
        weight, bias, eps = self.cond_norm
        memory = F.layer_norm(cond + self.cond_pos, (d,), weight, bias, eps).reshape(b * s, d)
        if self.kv is None:
            return []
        heads = self.n_heads
        head_dim = d // heads
        kv = torch.addmm(self.kv[0], memory, self.kv[1])  # (B S, n_layers 2D)
        kv = kv.view(b, s, len(self.blocks), 2, heads, head_dim).permute(2, 3, 0, 4, 1, 5)  # (L, 2, B, heads, S, dh)
        folded = []
        for i, block in enumerate(self.blocks):
            key, value = kv[i, 0], kv[i, 1]
            q_bias, q_weight = block["cross_q"]  # (D,), (D, D) = W_q^T
            scale = head_dim ** -0.5
            keys = torch.einsum("dhe,bhse->bdhs", q_weight.view(d, heads, head_dim), key) * scale
            key_bias = torch.einsum("he,bhse->bhs", q_bias.view(heads, head_dim), key) * scale
            o_weight = block["cross_out"][1]  # (D, D) = W_o^T, rows = input (head-major)
            values = torch.einsum("bhse,heo->bhso", value, o_weight.view(heads, head_dim, d))
            folded.append((keys.reshape(b, d, heads * s).contiguous(), key_bias.reshape(b, 1, heads * s).contiguous(),
                           values.reshape(b, heads * s, d).contiguous()))
        return folded

    def __call__(self, index: int, sample: torch.Tensor,
                 memory: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """The DiT's output at step ``index`` of the schedule: ``sample`` (B, H, A) -> (B, H, A); see :meth:`observe`."""
        b, h, _ = sample.shape
        d, heads, s = self.d_model, self.n_heads, self.n_cond_tokens
        head_dim = d // heads
        step = self.steps[index]
        x = (torch.matmul(sample, self.action_in[1]) + self.action_bias).view(b * h, d)
        for block, modulation, (keys, key_bias, values) in zip(self.blocks, step["blocks"], memory, strict=True):
            w1, s1, g1, w2, s2, g2, w3, s3, g3 = modulation
            eps1, eps2, eps3 = block["eps"]
            y = F.layer_norm(x, (d,), w1, s1, eps1)
            qkv = torch.addmm(block["self_in"][0], y, block["self_in"][1])
            q, k, v = qkv.view(b, h, 3, heads, head_dim).permute(2, 0, 3, 1, 4)
            y = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b * h, d)
            x = torch.addcmul(x, g1, torch.addmm(block["self_out"][0], y, block["self_out"][1]))
            y = F.layer_norm(x, (d,), w2, s2, eps2).view(b, h, d)
            scores = torch.baddbmm(key_bias, y, keys).view(b, h, heads, s)
            attention = torch.softmax(scores, dim=-1).view(b, h, heads * s)
            y = torch.baddbmm(block["cross_out"][0], attention, values).view(b * h, d)
            x = torch.addcmul(x, g2, y)
            y = F.layer_norm(x, (d,), w3, s3, eps3)
            x = torch.addcmul(x, g3, torch.addmm(block["fc2"][0], _gelu_tanh(torch.addmm(block["fc1"][0], y,
                                                                                       block["fc1"][1])),
                                                 block["fc2"][1]))
        scale, shift = step["final"]
        y = F.layer_norm(x, (d,), scale, shift, self.eps)
        return torch.addmm(self.action_out[0], y, self.action_out[1]).view(b, h, self.action_dim)


_GELU_SIGMOID_SCALE = 2.0 * math.sqrt(2.0 / math.pi)


def _gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """``F.gelu(x, approximate="tanh")`` as ``x * sigmoid(2 sqrt(2/pi) (x + 0.044715 x^3))``.

    The identity ``(1 + tanh(z)) / 2 = sigmoid(2 z)``; torch's CPU tanh-GELU took 63 us on (16, 1024)
    against 40 us for this form (measured on the 2-core AMD EPYC development machine), agreeing to 5e-7.
    """
    z = torch.addcmul(x, x * x, x, value=0.044715)
    return x * torch.sigmoid(z.mul_(_GELU_SIGMOID_SCALE))


def _conv1d_gemm(conv: nn.Conv1d) -> Callable[[torch.Tensor], torch.Tensor]:
    """``conv`` as one GEMM over unfolded windows: ``(B, C_in, L)`` -> ``(B, C_out, L_out)``.

    At the U-Net's sizes (up to 2048 channels, 4 to 16 positions) ``F.conv1d`` took 2 to 3.5x the
    time of this (7.1 ms against 2.0 ms for 1024 -> 1024 channels, kernel 5, length 4, one core of the
    development machine). The weight ``(C_out, C_in, k)`` is used as the view ``(C_out, C_in k)``:
    no copy, and the window columns are laid out channel-major to match.
    """
    if conv.dilation != (1,) or conv.groups != 1 or not isinstance(conv.padding, tuple):
        raise ValueError(f"fast DDIM: unsupported Conv1d {conv}")
    (kernel,), (stride,), (padding,) = conv.kernel_size, conv.stride, conv.padding
    out_channels = conv.out_channels
    weight = conv.weight.detach().reshape(out_channels, -1).t()  # (C_in k, C_out), a transposed view
    bias = conv.bias.detach()

    def run(x: torch.Tensor) -> torch.Tensor:
        b, channels, _ = x.shape
        if padding:
            x = F.pad(x, (padding, padding))
        columns = x.unfold(2, kernel, stride)  # (B, C_in, L_out, k)
        length = columns.shape[2]
        columns = columns.permute(0, 2, 1, 3).reshape(b * length, channels * kernel)
        return torch.addmm(bias, columns, weight).view(b, length, out_channels).transpose(1, 2)

    return run


def _conv_block(block: Conv1dBlock) -> Callable[[torch.Tensor], torch.Tensor]:
    conv, norm, _ = block
    convolve = _conv1d_gemm(conv)
    groups, norm_weight, norm_bias, eps = norm.num_groups, norm.weight.detach(), norm.bias.detach(), norm.eps

    def run(x: torch.Tensor) -> torch.Tensor:
        return F.mish(F.group_norm(convolve(x), groups, norm_weight, norm_bias, eps))

    return run


def _conv(conv: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    """Conv1d / ConvTranspose1d / Identity as a function of the activation (weights detached)."""
    if isinstance(conv, nn.Identity):
        return lambda x: x
    if isinstance(conv, nn.ConvTranspose1d):
        weight, bias, stride, padding = conv.weight.detach(), conv.bias.detach(), conv.stride, conv.padding
        return lambda x: F.conv_transpose1d(x, weight, bias, stride=stride, padding=padding)
    return _conv1d_gemm(conv)


class _FastResidualBlock:
    """A FiLM residual block whose FiLM layer is split into a timestep part and an observation part.

    ``film(cat(time, obs)) = W_t mish(time) + W_o mish(obs) + b`` (Mish is elementwise), so the
    timestep part is computed once per schedule and the observation part once per re-plan.
    """

    def __init__(self, block: ConditionalResidualBlock1D, time: torch.Tensor) -> None:
        self.block1 = _conv_block(block.block1)
        self.block2 = _conv_block(block.block2)
        self.residual = _conv(block.residual)
        linear = block.film[1]
        time_dim = time.shape[-1]
        weight = linear.weight.detach()
        self.channels = weight.shape[0] // 2
        self.time_part = torch.addmm(linear.bias.detach(), F.mish(time), weight[:, :time_dim].t())  # (K, 2C)
        self.obs_weight = weight[:, time_dim:].t().contiguous()  # (S D, 2C)

    def observe(self, mish_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``mish(obs tokens flattened)`` (B, S D) -> FiLM (scale, bias) per step, each ``(K, B, C, 1)``."""
        film = self.time_part[:, None] + torch.mm(mish_obs, self.obs_weight)[None]
        return film[..., :self.channels, None], film[..., self.channels:, None]

    def __call__(self, x: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return self.block2(torch.addcmul(bias, scale, self.block1(x))) + self.residual(x)


class FastUnet:
    """A :class:`ConditionalUnet1D` with its FiLM conditioning precomputed (timesteps per schedule, obs per re-plan).

    Args:
        net: the U-Net (read, not modified).
        timesteps: (K,) the schedule's timesteps.
    """

    def __init__(self, net: ConditionalUnet1D, timesteps: torch.Tensor) -> None:
        self.horizon, self.action_dim = net.horizon, net.action_dim
        self.n_cond_tokens, self.d_model = net.n_cond_tokens, net.d_model
        dtype = net.time_mlp[0].weight.dtype
        time = net.time_mlp(timestep_embedding(timesteps.reshape(-1), net.time_dim).to(dtype))  # (K, time_dim)
        self.down = [(_FastResidualBlock(res1, time), _FastResidualBlock(res2, time), _conv(downsample))
                     for res1, res2, downsample in net.down]
        self.mid = [_FastResidualBlock(block, time) for block in net.mid]
        self.up = [(_FastResidualBlock(res1, time), _FastResidualBlock(res2, time), _conv(upsample))
                   for res1, res2, upsample in net.up]
        self.final_block = _conv_block(net.final[0])
        self.final_conv = _conv(net.final[1])
        self.blocks = [b for level in self.down for b in level[:2]] + self.mid + [b for level in self.up
                                                                                   for b in level[:2]]

    def observe(self, cond: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Observation tokens ``(B, S, D)`` -> every block's FiLM (scale, bias), ``(K, B, C, 1)`` each, in call order."""
        if cond.shape[1:] != (self.n_cond_tokens, self.d_model):
            raise ValueError(f"unet cond: shape {tuple(cond.shape)}, "
                             f"expected (B, {self.n_cond_tokens}, {self.d_model})")
        mish_obs = F.mish(cond.flatten(1))
        return [block.observe(mish_obs) for block in self.blocks]

    def __call__(self, index: int, sample: torch.Tensor, films: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """The U-Net's output at step ``index``: ``sample`` (B, H, A) -> (B, H, A)."""
        film = iter([(scale[index], bias[index]) for scale, bias in films])
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, *next(film)), *next(film))
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, *next(film))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, *next(film)), *next(film)))
        return self.final_conv(self.final_block(x)).transpose(1, 2)


def _weights_key(module: nn.Module) -> tuple:
    """Identity, version counter, storage, dtype and device of every parameter and buffer of ``module``.

    Any in-place update (optimiser step, EMA, ``load_state_dict``'s copy) bumps a tensor's version;
    ``param.data = ...`` and ``.to()`` change its storage; ``load_state_dict(assign=True)`` its identity.
    """
    return tuple((id(t), t._version, t.data_ptr(), t.dtype, t.device)
                 for t in (*module.parameters(), *module.buffers()))


class FastSampler:
    """DDIM sampling through :class:`FastDiT` / :class:`FastUnet`, cached per (steps, device) and per weights.

    Not thread-safe (as the policy): one sampler per policy, used by one thread at a time.
    """

    def __init__(self, trace: bool = False) -> None:
        self.trace = trace
        # (steps, device) -> (weights key, plan, fast head, traced loops by (sample shape, cond shape))
        self._cache: dict[tuple[int, torch.device], tuple[tuple, DDIMPlan, FastDiT | FastUnet, dict]] = {}

    def __deepcopy__(self, memo: dict) -> FastSampler:
        # A copied policy (the EMA's) has other tensors: its cache would never match, so do not copy it.
        return FastSampler(self.trace)

    def clear(self) -> None:
        """Drop every cached schedule."""
        self._cache.clear()

    def prepare(self, net: nn.Module, scheduler: DDIMScheduler, num_inference_steps: int,
                device: torch.device) -> tuple[DDIMPlan, FastDiT | FastUnet, dict]:
        """The schedule's coefficients, the head's inference form and its traced loops, rebuilt if the weights changed."""
        key = (num_inference_steps, device)
        weights = _weights_key(net)
        cached = self._cache.get(key)
        if cached is not None and cached[0] == weights:
            return cached[1], cached[2], cached[3]
        plan = ddim_plan(scheduler, num_inference_steps, device)
        if isinstance(net, DiT):
            fast: FastDiT | FastUnet = FastDiT(net, plan.timesteps)
        elif isinstance(net, ConditionalUnet1D):
            fast = FastUnet(net, plan.timesteps)
        else:
            raise TypeError(f"fast DDIM: no fast path for head {type(net).__name__}")
        self._cache = {k: v for k, v in self._cache.items() if v[0] == weights}  # stale weights: drop
        loops: dict = {}
        self._cache[key] = (weights, plan, fast, loops)
        return plan, fast, loops

    def sample(self, net: nn.Module, scheduler: DDIMScheduler, cond: torch.Tensor, sample: torch.Tensor,
               num_inference_steps: int) -> torch.Tensor:
        """DDIM-denoise ``sample`` (B, H, A) conditioned on ``cond`` (B, S, D); the reference loop's result."""
        plan, fast, loops = self.prepare(net, scheduler, num_inference_steps, sample.device)

        def denoise(sample: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
            memory = fast.observe(cond)
            for index in range(len(plan.timesteps)):
                sample = plan.step(index, fast(index, sample, memory).float(), sample)
            return sample

        if not self.trace:
            return denoise(sample, cond)
        shapes = (tuple(sample.shape), sample.dtype, tuple(cond.shape), cond.dtype)
        loop = loops.get(shapes)
        if loop is None:
            with warnings.catch_warnings():
                # The trace fixes the shapes and the Python control flow; it is keyed on the shapes.
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                loop = loops[shapes] = torch.jit.trace(denoise, (sample, cond), check_trace=False)
        return loop(sample, cond)
