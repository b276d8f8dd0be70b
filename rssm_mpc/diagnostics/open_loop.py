"""Open-loop video prediction of an image model (PlaNet's figure): true frames against imagined ones."""

from __future__ import annotations

from typing import Sequence

import torch

from rssm_mpc import keys

#: The steps ahead the figure shows (PlaNet shows a filtered context, then open-loop frames).
OPEN_LOOP_STEPS = (1, 5, 10, 15)


@torch.no_grad()
def open_loop_prediction(
    model, episodes: Sequence, steps: Sequence[int] = OPEN_LOOP_STEPS, start: int = 5, sample: bool = False
) -> dict:
    """Filter each episode up to ``start``, imagine ``max(steps)`` steps under its actions, decode the frames.

    Args:
        model: a world model of image observations (``model.image_shape`` set).
        episodes: tensordicts (``observation`` as flat frames, ``action``), long enough for ``start +
            max(steps) + 1`` steps (shorter ones are left out).
        steps: the steps ahead shown and scored.
        start: the filtered step the imagination starts from.
        sample: sample the posterior and prior, or take their modes (the sharpest frames).

    Returns:
        ``true`` and ``predicted``: uint8 ``[episodes, len(steps), H, W, C]`` frames; ``steps``; ``rmse``: the
        per-pixel RMSE (0..255) at each step over those episodes.
    """
    shape = getattr(model, "image_shape", None)
    if shape is None:
        raise ValueError("open_loop_prediction: the model reads state vectors, not frames (image_shape is None)")
    horizon = max(steps)
    used = [e for e in episodes if e.shape[0] >= start + horizon + 1]
    if not used:
        raise ValueError(f"open_loop_prediction: no episode has {start + horizon + 1} steps")
    obs = torch.stack([e.get(keys.OBSERVATION)[: start + horizon + 1] for e in used]).to(model.device)
    act = torch.stack([e.get(keys.ACTION)[: start + horizon + 1] for e in used]).to(model.device, torch.float32)
    post = model.observe(obs[:, : start + 1], act[:, : start + 1], sample=sample)
    h, s = post["det_states"][:, start], post["stoch_states"][:, start]
    imagined = model.imagine(h, s, act[:, start : start + horizon], sample=sample)
    index = torch.tensor(list(steps), device=obs.device)
    predicted = imagined["obs_preds"][:, index - 1].round().clamp(0, 255)
    true = obs[:, start + index].float()
    rmse = (predicted - true).pow(2).mean((0, 2)).sqrt()

    def images(x):
        return x.to(torch.uint8).unflatten(-1, tuple(shape)).movedim(-3, -1).cpu()

    return {"true": images(true), "predicted": images(predicted), "steps": list(steps),
            "rmse": {k: float(v) for k, v in zip(steps, rmse)}}  # fmt: skip
