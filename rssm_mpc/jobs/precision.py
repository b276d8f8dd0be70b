"""``planner.dtype=auto``: bfloat16 products where the hardware has bfloat16 matrix units and the ranking holds.

bfloat16 is a lever only on hardware built for it: on a CPU with AMX or AVX-512-BF16
units the planner's products run several times faster; on a CPU without them (AVX2
only) the same products are emulated and about 8x *slower* (measured: 639 ms against
83 ms per planning step). So ``auto`` picks bfloat16 only when

1. the device has bfloat16 matrix units (:func:`has_bf16_matrix_units`: CPU flags
   ``amx_bf16`` or ``avx512_bf16``; a CUDA device that supports bfloat16), and
2. the model's candidates rank the same in bfloat16 as in float32
   (:func:`ranking_agreement`: rank correlation and elite overlap on imagined
   candidates from the model's own latent states, above :data:`MIN_RANK_CORRELATION`
   and :data:`MIN_ELITE_OVERLAP`),

and float32 otherwise. Models without a fast path plan in their own precision.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import OneHot

from rssm_mpc import keys
from rssm_mpc.envs import ImaginationEnv

MIN_RANK_CORRELATION = 0.98
MIN_ELITE_OVERLAP = 0.8


@functools.lru_cache(maxsize=None)
def _cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def has_bf16_matrix_units(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware (AMX / AVX-512-BF16 CPUs, bf16-capable GPUs)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    return bool({"amx_bf16", "avx512_bf16"} & _cpu_flags())


def ranking_agreement(
    model, action_spec, dtype: torch.dtype, candidates: int = 256, horizon: int = 5, top_k: int = 25, starts: int = 8
) -> tuple[float, float]:
    """Spearman correlation of candidate returns and overlap of the top-``top_k`` sets, ``dtype`` against float32.

    Random action sequences inside the spec's bounds (random choices for discrete actions), imagined on the
    model's fast path (prior modes, no sampling noise) from ``starts`` latent states reached by imagining
    random actions from the initial state. Uses its own random generator: the caller's
    draws are unchanged.
    """
    device = model.device
    generator = torch.Generator(device="cpu").manual_seed(0)

    def uniform(*shape):
        """Random actions ``[*shape, *action_spec.shape]`` in the spec's own form, from this function's generator."""
        if action_spec.domain == "discrete":
            n = int(action_spec.space.n)
            index = torch.randint(n, shape, generator=generator)
            if isinstance(action_spec, OneHot):
                return torch.nn.functional.one_hot(index, n).to(action_spec.dtype).to(device)
            return index.reshape(*shape, *action_spec.shape).to(action_spec.dtype).to(device)
        low = action_spec.space.low.reshape(-1).float().cpu()
        high = action_spec.space.high.reshape(-1).float().cpu()
        flat = low + (high - low) * torch.rand(*shape, low.numel(), generator=generator)
        return flat.reshape(*shape, *action_spec.shape).to(device)

    env = ImaginationEnv(model, action_spec, sample=False)
    fast_path = model.fast_path
    kept = fast_path.matmul_dtype
    try:
        with torch.no_grad():
            fast_path.matmul_dtype = None
            h0 = torch.zeros(starts, model.det_size, device=device)
            s0 = model.prior(h0, sample=False).sample
            warm_actions = uniform(starts, 10).float().reshape(starts, 10, -1)
            if action_spec.domain == "discrete" and not isinstance(action_spec, OneHot):
                warm_actions = torch.nn.functional.one_hot(
                    warm_actions[..., 0].long(), int(action_spec.space.n)
                ).float()
            warm = model.imagine(h0, s0, warm_actions, sample=False, decode=False)
            td = TensorDict(
                {keys.DET_STATE: warm["det_states"][:, -1], keys.STOCH_STATE: warm["stoch_states"][:, -1]}, [starts]
            )
            start = td.unsqueeze(-1).expand(starts, candidates)
            actions = uniform(starts, candidates, horizon)
            reference = env.imagine(start, actions)[keys.NEXT, keys.REWARD].sum((-1, -2))
            fast_path.matmul_dtype = dtype
            low_precision = env.imagine(start, actions)[keys.NEXT, keys.REWARD].sum((-1, -2))
    finally:
        fast_path.matmul_dtype = kept
    ranks = lambda r: r.argsort(-1).argsort(-1).float()  # noqa: E731
    a, b = ranks(reference), ranks(low_precision)
    a, b = a - a.mean(-1, keepdim=True), b - b.mean(-1, keepdim=True)
    spearman = float(((a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))).mean())
    top_a, top_b = reference.topk(top_k, -1).indices, low_precision.topk(top_k, -1).indices
    overlap = float(torch.stack([torch.isin(x, y).float().mean() for x, y in zip(top_a, top_b)]).mean())
    return spearman, overlap


def resolve_planner_dtype(setting: str, model, action_spec) -> tuple[str, str]:
    """The precision to plan in for ``planner.dtype=setting``, and why: ``("bfloat16" | "float32", reason)``."""
    if setting != "auto":
        return setting, f"planner.dtype={setting}"
    if getattr(model, "fast_path", None) is None:
        return "float32", "planner.dtype=auto: float32 (the model has no fast path)"
    if not has_bf16_matrix_units(model.device):
        return "float32", f"planner.dtype=auto: float32 ({model.device} has no bfloat16 matrix units)"
    if model.fast_path.layers() is None:
        return "float32", "planner.dtype=auto: float32 (the model's networks do not take the fused fast path)"
    rho, overlap = ranking_agreement(model, action_spec, torch.bfloat16)
    if rho < MIN_RANK_CORRELATION or overlap < MIN_ELITE_OVERLAP:
        return "float32", (
            f"planner.dtype=auto: float32 (bfloat16 ranks this model's candidates differently: rank correlation "
            f"{rho:.3f}, elite overlap {overlap:.0%} against float32; needed: {MIN_RANK_CORRELATION} and "
            f"{MIN_ELITE_OVERLAP:.0%})"
        )
    return "bfloat16", (
        f"planner.dtype=auto: bfloat16 ({model.device} has bfloat16 matrix units; rank correlation {rho:.3f}, "
        f"elite overlap {overlap:.0%} against float32)"
    )
