"""Trajectory sampling through an RSSM ensemble in one fused loop over stacked member weights.

With ``propagation="ts_inf"`` and no imagined states wanted (a planner ranking
candidates by their rewards), member ``e`` imagines candidates ``e, e + E, ...``
only. Run member by member, that is ``E`` calls of the fused kernel
(:mod:`rssm_mpc.models.fused`) on ``1 / E`` of the rows each: the arithmetic of
one RSSM, but ``E`` times its per-step operations, each on fewer rows. This
loop runs the same steps once for all members: every product is one batched
product over the members' stacked weights (``[E, rows, in] @ [E, in, out]``),
every element-wise step and the categorical sampler run once on all rows, and
the sampled classes index one table of all members' rows. The arithmetic is
the fused kernel's (each member's weights as its own kernel packs them) and
the uniform numbers are drawn member by member as those calls draw them, so
every candidate gets the same samples and, to float rounding, the same rewards
as the member-by-member calls give it.

It runs on a CPU in float32, for members whose layers the fused kernel packs
and equal numbers of candidates per member; :meth:`RSSMEnsemble.imagine` falls
back to the member-by-member calls otherwise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from rssm_mpc.models.fused import _activation_

if TYPE_CHECKING:
    from rssm_mpc.models.rssm import RSSM

#: The per-member weights of the fused kernel that the stacked loop multiplies by.
_STACKED = ("w_h0", "bias_in", "table", "table_biased", "w_a", "b_ih", "w_ih", "w_hrz", "w_hx", "b_hn", "b_p1_f32",
            "w_p2", "b_p2", "w_rout", "b_rout")  # fmt: skip


class StackedTrajectorySampling:
    """The stacked ``ts_inf`` loop of an ensemble's members (not a module: a cache of their stacked weights)."""

    def __init__(self):
        self._cache = None

    def weights(self, members: list["RSSM"], layers: list) -> tuple[list[dict], dict]:
        """Each member's fused-kernel weights and their stack, rebuilt when a member's own cache is."""
        per_member = [m.fast_path.weights(lay, torch.float32) for m, lay in zip(members, layers)]
        stamp = tuple(id(w) for w in per_member)
        if self._cache is not None and self._cache[0] == stamp:
            return per_member, self._cache[1]
        stacked = {key: torch.stack([w[key] for w in per_member]) for key in _STACKED}
        stacked["reward_hidden"] = [
            (torch.stack([w["reward_hidden"][i][0] for w in per_member]),
             torch.stack([w["reward_hidden"][i][1] for w in per_member])[:, None])
            for i in range(len(per_member[0]["reward_hidden"]))
        ]  # fmt: skip
        stoch = members[0].stoch_size
        stacked["table_biased"] = stacked["table_biased"].reshape(len(members) * stoch, -1)
        self._cache = (stamp, stacked)
        return per_member, stacked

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
        first = members[0]
        count = len(members)
        per_member, w = self.weights(members, layers)
        batch, horizon = actions.shape[1:-2], actions.shape[-2]
        start = torch.broadcast_shapes(*(h.shape[:-1] for h in hs), *(s.shape[:-1] for s in ss))
        start = (1,) * (len(batch) - len(start)) + tuple(start)  # aligned with the batch under the members' dim
        rows = batch.numel()
        total = count * rows
        det, stoch, hidden = first.det_size, first.stoch_size, per_member[0]["hidden"]
        cats = first.num_categoricals
        act, device, f32 = per_member[0]["activation"], actions.device, torch.float32
        actions = actions.reshape(count, rows, horizon, first.action_dim).float()
        buffer = lambda *shape, dtype=f32: torch.empty(*shape, dtype=dtype, device=device)  # noqa: E731

        h0 = torch.stack([h.expand(*start, det).reshape(-1, det) for h in hs]).float()  # [E, r0, det]
        safe_exp = all(m.fast_path._logits_bounded(h, pw) for m, h, pw in zip(members, h0, per_member))
        uniforms = None
        if sample and horizon > 1:
            # Member by member, as each member's own kernel draws them: the same samples as those calls.
            scale = 1.0 / (1.0 - first.unimix)
            uniforms = torch.cat([torch.empty(horizon - 1, rows, cats, device=device).uniform_(0.0, scale)
                                  for _ in members], 1)  # fmt: skip

        # First step: the start states' products, at their own batch shape.
        lead = (count, *start)
        ones = (1,) * len(start)
        hw0 = torch.bmm(h0, w["w_h0"])  # [E, r0, h W_hr | h W_hz | h W_hn | h W_rh]
        s0 = torch.stack([s.expand(*start, stoch).reshape(-1, stoch) for s in ss]).float()
        shared = torch.baddbmm(w["bias_in"][:, None], s0, w["table"])
        shared[..., hidden:].add_(hw0[..., 3 * det :])
        pre = torch.bmm(actions[:, :, 0], w["w_a"]).view(count, *batch, 2 * hidden)
        pre = pre.add_(shared.view(*lead, 2 * hidden)).view(total, 2 * hidden)
        gh0 = hw0[..., : 3 * det].reshape(*lead, 3 * det)
        h = h0.view(*lead, det).expand(count, *batch, det).reshape(total, det)

        outputs = w["w_rout"].shape[-1]
        heads = buffer(horizon, count, rows, outputs)
        scratch = buffer(total, 2 * hidden)
        reward_bufs = [buffer(total, hidden) for _ in range(min(2, len(w["reward_hidden"])))]
        tmp, h_tmp, gi = buffer(total, hidden), buffer(total, det), buffer(total, 3 * det)
        hx = buffer(total, det + 2 * hidden)
        logits_e = buffer(count, stoch, rows)
        index = buffer(total, cats, dtype=torch.long)
        member_rows = (torch.arange(count, device=device) * stoch).repeat_interleave(rows)[:, None]
        bags = torch.arange(0, total * cats, cats, device=device)
        logits, sampler = first.fast_path._class_sampler(total, uniforms, sample, safe_exp, per_member[0], device,
                                                         (gi, scratch))  # fmt: skip
        b_hn = w["b_hn"][:, None]

        def by_member(x, width):
            return x.view(count, rows, width)

        for k in range(horizon):
            _activation_(act, pre, scratch)
            x, r = pre[:, :hidden], pre[:, hidden:]
            for i, (w_i, b_i) in enumerate(w["reward_hidden"]):
                out = reward_bufs[i % 2]
                torch.baddbmm(b_i, by_member(r, hidden), w_i, out=by_member(out, hidden))
                r = _activation_(act, out, tmp)
            torch.baddbmm(w["b_rout"][:, None], by_member(r, hidden), w["w_rout"], out=heads[k])
            if k == horizon - 1:
                break
            torch.baddbmm(w["b_ih"][:, None], by_member(x, hidden), w["w_ih"], out=by_member(gi, 3 * det))
            if k == 0:
                g = gi.view(count, *batch, 3 * det)
                rz = g[..., : 2 * det].add_(gh0[..., : 2 * det]).sigmoid_()
                h_n = gh0[..., 2 * det :].add_(b_hn.view(count, *ones, det))
            else:
                # h's r and z products accumulate onto the input's.
                g = gi
                by_member(g, 3 * det)[..., : 2 * det].baddbmm_(by_member(h, det), w["w_hrz"])
                rz = g[:, : 2 * det].sigmoid_()
                by_member(hx, det + 2 * hidden)[..., :det].add_(b_hn)
                h_n = hx[:, :det]
            n = g[..., 2 * det :].addcmul_(rz[..., :det], h_n).tanh_()
            torch.lerp(n.reshape(total, det), h, rz[..., det:].reshape(total, det), out=h_tmp)
            h = h_tmp
            torch.bmm(by_member(h, det), w["w_hx"], out=by_member(hx, det + 2 * hidden))
            by_member(hx, det + 2 * hidden)[..., det + hidden :].add_(w["b_p1_f32"][:, None])
            p1 = _activation_(act, hx[:, det + hidden :], scratch[:, :hidden])
            # Prior logits class-major over all rows: [class, categorical, member, row].
            torch.baddbmm(w["b_p2"], w["w_p2"], by_member(p1, hidden).transpose(1, 2), out=logits_e)
            logits.view(stoch, count, rows).copy_(logits_e.transpose(0, 1))
            sampler(k, index)
            index.add_(member_rows)  # each member's rows of the stacked table
            pre = torch.embedding_bag(w["table_biased"], index.view(-1), bags, False, 0)[0]
            by_member(pre, 2 * hidden).baddbmm_(actions[:, :, k + 1], w["w_a"])
            pre[:, hidden:].add_(hx[:, det : det + hidden])
        heads = heads.permute(1, 2, 0, 3)  # [E, rows, H, outputs]
        rewards = heads[..., :1] * first.reward_scale + first.reward_loc
        out = {"reward_preds": rewards.reshape(count, *batch, horizon, 1)}
        if first.predicts_termination:
            out["termination_logits"] = heads[..., 1:].reshape(count, *batch, horizon, 1)
        return out
