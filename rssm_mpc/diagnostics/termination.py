"""How well a world model predicts the end of an episode (a failure, not a time limit)."""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase

from rssm_mpc import keys


@torch.no_grad()
def diagnose_termination(model, episodes: Sequence[TensorDictBase]) -> dict:
    """Termination predicted from the filtered latent states of real episodes, against ``("next", "terminated")``.

    Args:
        model: a world model with ``predicts_termination`` (e.g. ``RSSM(..., termination=True)``).
        episodes: ``[T]`` tensordicts, one episode each (``observation``, ``action``, ``("next", "terminated")``).

    Returns:
        ``transitions``, ``terminations``; ``recall`` (share of the real terminations with
        predicted probability > 0.5), ``false_alarm_rate`` (share of the other transitions
        above 0.5), ``mean_p_terminal`` and ``mean_p_other`` (mean predicted probabilities).
    """
    if not getattr(model, "predicts_termination", False):
        raise ValueError(f"{type(model).__name__} does not predict termination")
    probs, targets = [], []
    for episode in episodes:
        obs = episode.get(keys.OBSERVATION)[None].to(model.device, torch.float32)
        actions = episode.get(keys.ACTION)[None].to(model.device, torch.float32)
        post = model.observe(obs, actions, sample=False)
        logit = model.termination_logit(post["det_states"], post["stoch_states"], actions)
        probs.append(torch.sigmoid(logit).reshape(-1).cpu())
        targets.append(episode.get((keys.NEXT, keys.TERMINATED)).reshape(-1).bool().cpu())
    if not probs:
        raise ValueError("diagnose_termination: no episodes")
    p, t = torch.cat(probs), torch.cat(targets)
    flagged = p > 0.5
    nan = float("nan")
    return {
        "transitions": int(t.numel()),
        "terminations": int(t.sum()),
        "recall": float(flagged[t].float().mean()) if t.any() else nan,
        "false_alarm_rate": float(flagged[~t].float().mean()) if (~t).any() else nan,
        "mean_p_terminal": float(p[t].mean()) if t.any() else nan,
        "mean_p_other": float(p[~t].mean()) if (~t).any() else nan,
    }
