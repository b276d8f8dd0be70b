"""Trajectory sampling through an RSSM ensemble in one fused loop over stacked member weights.

With ``propagation="ts_inf"`` and no imagined states wanted (a planner ranking candidates by their rewards),
member ``e`` imagines candidates ``e, e + E, ...`` only. Run member by member, that is ``E`` calls of the fused
kernel (:mod:`rssm_mpc.models.fused`) on ``1 / E`` of the rows each: the arithmetic of one RSSM, but ``E`` times
its per-step operations, each on fewer rows. Here the same loop (:func:`~rssm_mpc.models.fused.fused_rollout`)
runs once for all members, on their stacked weights (:meth:`PackedWeights.stack`): every product is one batched
product (``[E, rows, in] @ [E, in, out]``), every element-wise step and the categorical sampler run once on all
rows, and the sampled classes index one table of all members' rows. The uniform numbers are drawn member by
member as those calls draw them, so every candidate gets the same samples and, to float rounding, the same
rewards as the member-by-member calls give it.

It runs on a CPU in float32, for members whose layers the fused kernel packs and equal numbers of candidates per
member; :meth:`RSSMEnsemble.imagine` falls back to the member-by-member calls otherwise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from rssm_mpc.models.fused import PackedWeights, fused_rollout

if TYPE_CHECKING:
    from rssm_mpc.models.rssm import RSSM


class StackedTrajectorySampling:
    """The stacked ``ts_inf`` loop of an ensemble's members (not a module: a cache of their stacked weights)."""

    def __init__(self):
        self._cache = None

    def weights(self, members: list["RSSM"], layers: list) -> tuple[list[PackedWeights], PackedWeights]:
        """Each member's fused-kernel weights and their stack, rebuilt when a member's own cache is."""
        per_member = [m.fast_path.weights(lay, torch.float32) for m, lay in zip(members, layers)]
        stamp = tuple(map(id, per_member))  # the cache holds those weights: their ids stay theirs
        if self._cache is None or self._cache[0] != stamp:
            self._cache = (stamp, per_member, PackedWeights.stack(per_member))
        return per_member, self._cache[2]

    @staticmethod
    def applies(members: list["RSSM"], h: torch.Tensor, candidates: int) -> list | None:
        """The members' layers when the stacked loop can run (else ``None``)."""
        if torch.is_grad_enabled() or h.device.type != "cpu" or candidates % len(members):
            return None
        paths = [m.fast_path for m in members]
        if any(p.matmul_dtype not in (None, torch.float32) for p in paths):
            return None
        layers = [p.layers() for p in paths]
        if any(lay is None for lay in layers) or len({lay.activation for lay in layers}) != 1:
            return None
        if any(lay.gru.weight_ih.dtype != torch.float32 for lay in layers):
            return None
        return layers

    def __call__(self, members, layers, hs, ss, actions, sample: bool) -> dict[str, torch.Tensor]:
        """Rewards (and termination logits) ``[E, *batch, H, 1]`` of member ``e`` on ``actions[e]``.

        ``hs``, ``ss``: each member's start states (``[*start, det]``, ``[*start, stoch]``, the same
        ``start`` for all, broadcastable to ``batch``); ``actions``: ``[E, *batch, H, action_dim]``.
        """
        first, count = members[0], len(members)
        per_member, w = self.weights(members, layers)
        batch, horizon = actions.shape[1:-2], actions.shape[-2]
        start = torch.broadcast_shapes(*(h.shape[:-1] for h in hs), *(s.shape[:-1] for s in ss))
        start = (1,) * (len(batch) - len(start)) + tuple(start)  # aligned with the batch
        rows, det, stoch = batch.numel(), first.det_size, first.stoch_size
        h0 = torch.stack([h.expand(*start, det).reshape(-1, det) for h in hs]).float()  # [E, r0, det]
        s0 = torch.stack([s.expand(*start, stoch).reshape(-1, stoch) for s in ss]).float()
        safe_exp = all(pw.logits_bounded(h) for pw, h in zip(per_member, h0))
        uniforms = None
        if sample and horizon > 1:
            # Member by member, as each member's own kernel draws them: the same samples as those calls.
            scale = 1.0 / (1.0 - first.unimix)
            uniforms = torch.cat([torch.empty(horizon - 1, rows, first.num_categoricals, device=actions.device)
                                  .uniform_(0.0, scale) for _ in members], 1)  # fmt: skip
        flat = actions.reshape(count * rows, horizon, first.action_dim).float()
        heads = torch.empty(horizon, count * rows, w.w_reward_out.shape[-1], device=actions.device).transpose(0, 1)
        fused_rollout(w, h0.view(-1, det), s0.view(-1, stoch), flat, start, batch, uniforms, sample, safe_exp,
                      torch.float32, heads, None, None)  # fmt: skip
        heads = heads.view(count, rows, horizon, heads.shape[-1])
        rewards = heads[..., :1] * first.reward_scale + first.reward_loc
        out = {"reward_preds": rewards.reshape(count, *batch, horizon, 1)}
        if first.predicts_termination:
            out["termination_logits"] = heads[..., 1:].reshape(count, *batch, horizon, 1)
        return out
