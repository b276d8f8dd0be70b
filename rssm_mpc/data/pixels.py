"""Image observations: the env's rendered frames as the package's ``observation``.

``make_env(..., from_pixels=True)`` renders every agent step (gymnasium's ``render_mode="rgb_array"``, or
dm_control's headless MuJoCo renderer), resizes the frame to ``image_size x image_size`` RGB with
:class:`PixelsToObservation` (a torchrl transform) and writes it as ``observation``: a flat ``uint8`` vector of
the frame's ``3 x H x W`` values, channel-major. Stored as it comes, a 64 x 64 frame takes 12,288 bytes (a
collected step holds it twice, as ``observation`` and ``("next", "observation")``); :func:`frames` views a flat
observation as images, and the RSSM (``image_shape``) encodes it with convolutions.
"""

from __future__ import annotations

import os
import sys

import torch
from tensordict import TensorDictBase
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.envs.transforms import Transform

from rssm_mpc import keys

#: The frame size of image observations (PlaNet's and DreamerV3's 64 x 64).
IMAGE_SIZE = 64
#: The renderer dm_control uses without a display (its other headless one, osmesa, is not supported here).
HEADLESS_GL = "egl"


def frames(obs: torch.Tensor, image_shape) -> torch.Tensor:
    """A flat image observation ``[*batch, C*H*W]`` viewed as frames ``[*batch, C, H, W]``."""
    return obs.unflatten(-1, tuple(int(v) for v in image_shape))


def resize_frames(pixels: torch.Tensor, size: int) -> torch.Tensor:
    """``[*batch, H, W, C]`` uint8 frames -> ``[*batch, C, size, size]`` uint8 (bilinear, antialiased).

    torch resizes uint8 frames in their own type, from the ``[H, W, C]`` layout (about ten times faster than
    through float32 on a CPU, within one level of it).
    """
    x = pixels.movedim(-1, -3)
    if tuple(x.shape[-2:]) == (size, size):
        return x.contiguous()
    batch = x.shape[:-3]
    flat = x.reshape(-1, *x.shape[-3:])
    out = F.interpolate(flat, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return out.contiguous().reshape(*batch, x.shape[-3], size, size)


class PixelsToObservation(Transform):
    """The rendered frame (``pixels``, ``[H, W, C]`` uint8) as a flat ``observation`` of ``C*size*size`` uint8.

    The ``pixels`` entry is dropped; the observation spec says the new entry's shape, dtype and bounds.
    """

    def __init__(self, size: int = IMAGE_SIZE, in_key: str = "pixels", out_key: str = keys.OBSERVATION):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.size = int(size)

    def _convert(self, pixels: torch.Tensor) -> torch.Tensor:
        return resize_frames(pixels, self.size).flatten(-3)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pixels = next_tensordict.get(self.in_keys[0])
        next_tensordict.set(self.out_keys[0], self._convert(pixels))
        del next_tensordict[self.in_keys[0]]
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec[self.in_keys[0]]
        channels = int(spec.shape[-1])
        shape = (*spec.shape[:-3], channels * self.size * self.size)
        del observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Bounded(0, 255, shape=shape, dtype=torch.uint8, device=spec.device)
        return observation_spec


def image_shape(observation_spec, size: int = IMAGE_SIZE) -> tuple[int, int, int] | None:
    """``(C, size, size)`` of a flat image observation spec (uint8 of a size ``C * size * size``), else ``None``."""
    if observation_spec.dtype != torch.uint8 or len(observation_spec.shape) != 1:
        return None
    channels, rest = divmod(int(observation_spec.shape[-1]), size * size)
    return (channels, size, size) if rest == 0 and channels in (1, 3) else None


def use_headless_gl() -> None:
    """Make MuJoCo render without a display (``MUJOCO_GL=egl``) unless the user chose a backend.

    dm_control picks its renderer once, when it is first imported: call this before.

    Raises:
        ValueError: dm_control was imported already with another renderer (say what to set instead).
    """
    os.environ.setdefault("MUJOCO_GL", HEADLESS_GL)
    chosen = getattr(sys.modules.get("dm_control._render"), "BACKEND", None)
    if chosen is not None and chosen != os.environ["MUJOCO_GL"]:
        raise ValueError(
            f"dm_control chose the {chosen} renderer when it was imported, before frames were asked for; "
            f"start Python with MUJOCO_GL={os.environ['MUJOCO_GL']} set to render DeepMind Control frames"
        )


#: What a machine needs to render DeepMind Control frames, for the error a missing renderer gets.
DMC_RENDER_HELP = (
    "env.from_pixels=true on DeepMind Control renders with MuJoCo's headless EGL backend: it needs libEGL "
    "(Mesa's software renderer is enough, e.g. apt install libegl1 libgl1-mesa-dri; or an NVIDIA driver) and "
    "MUJOCO_GL=egl (set for you unless you set another); osmesa is not supported"
)

