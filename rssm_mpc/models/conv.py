"""Convolutional observation encoder and decoder for image observations (PlaNet / DreamerV3 form).

An image observation travels through the package as a flat vector: the frame's ``C x H x W`` values in
channel-major order (:func:`rssm_mpc.data.pixels.frames` views it as an image), so the replay buffer, the
losses and the diagnostics treat it as any other observation. These modules view it as an image inside.

The encoder is four convolutions of kernel 4 and stride 2 with ``depth, 2 depth, 4 depth, 8 depth`` channels
(64 -> 31 -> 14 -> 6 -> 2 pixels), flattened to ``32 depth`` features; the decoder maps a latent state through
a linear layer to ``32 depth`` channels at 1 x 1 and four transposed convolutions (kernels 5, 5, 6, 6, stride 2)
back to ``C x 64 x 64``. PlaNet uses ``depth=32``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

#: The frame size the convolutions take (height and width, pixels).
IMAGE_SIZE = 64
#: Channels the encoder takes: grayscale or RGB.
IMAGE_CHANNELS = (1, 3)


def check_image_shape(image_shape, depth: int) -> tuple[int, int, int]:
    """``image_shape`` as a ``(C, H, W)`` tuple, or a clear error for a shape the convolutions do not take."""
    try:
        shape = tuple(int(v) for v in image_shape)
    except (TypeError, ValueError):
        raise ValueError(f"RSSM: image_shape must be (channels, height, width), got {image_shape!r}") from None
    if len(shape) != 3 or shape[0] not in IMAGE_CHANNELS or shape[1:] != (IMAGE_SIZE, IMAGE_SIZE):
        raise ValueError(
            f"RSSM: image_shape={list(shape)} is not supported; the convolutional encoder takes "
            f"{' or '.join(f'[{c}, {IMAGE_SIZE}, {IMAGE_SIZE}]' for c in IMAGE_CHANNELS)} "
            f"(env.image_size={IMAGE_SIZE}: frames are resized to it)"
        )
    if not isinstance(depth, int) or isinstance(depth, bool) or depth <= 0:
        raise ValueError(f"RSSM: cnn_depth must be a positive integer, got {depth!r}")
    return shape


def check_image_model(image_shape, depth: int, obs_dim: int, embed_size: int | None) -> tuple[tuple, int]:
    """An image RSSM's ``(image_shape, embed_size)``: the shape checked against the observation size, the
    embedding the convolutions' features (``32 * depth``; another ``embed_size`` is refused)."""
    shape = check_image_shape(image_shape, depth)
    if obs_dim != math.prod(shape):
        raise ValueError(f"RSSM: obs_dim={obs_dim} is not the size of image_shape={list(shape)}")
    if embed_size not in (None, 32 * depth):
        raise ValueError(f"RSSM: embed_size={embed_size}: with image_shape the convolutions' features are the "
                         f"embedding, 32 x cnn_depth = {32 * depth}; leave embed_size unset")  # fmt: skip
    return shape, 32 * depth


class ConvEncoder(nn.Module):
    """Flat frames ``[*batch, C*64*64]`` (standardised) -> embeddings ``[*batch, 32 * depth]``."""

    def __init__(self, image_shape: tuple[int, int, int], depth: int, activation: type[nn.Module]):
        super().__init__()
        self.image_shape = tuple(image_shape)
        channels = [image_shape[0], depth, 2 * depth, 4 * depth, 8 * depth]
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            layers += [nn.Conv2d(c_in, c_out, 4, stride=2), activation()]
        self.net = nn.Sequential(*layers, nn.Flatten())
        self.out_features = 32 * depth

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[:-1]
        x = obs.reshape(-1, *self.image_shape)
        return self.net(x).reshape(*batch, self.out_features)


class ConvDecoder(nn.Module):
    """Latent features ``[*batch, in_features]`` -> flat frames ``[*batch, C*64*64]`` (standardised units)."""

    def __init__(self, in_features: int, image_shape: tuple[int, int, int], depth: int, activation: type[nn.Module]):
        super().__init__()
        self.image_shape = tuple(image_shape)
        self.project = nn.Linear(in_features, 32 * depth)
        self.net = nn.Sequential(
            nn.Unflatten(-1, (32 * depth, 1, 1)),
            nn.ConvTranspose2d(32 * depth, 4 * depth, 5, stride=2), activation(),
            nn.ConvTranspose2d(4 * depth, 2 * depth, 5, stride=2), activation(),
            nn.ConvTranspose2d(2 * depth, depth, 6, stride=2), activation(),
            nn.ConvTranspose2d(depth, image_shape[0], 6, stride=2),
        )  # fmt: skip
        self.out_features = math.prod(image_shape)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        batch = features.shape[:-1]
        x = self.net(self.project(features.reshape(-1, features.shape[-1])))
        return x.reshape(*batch, self.out_features)
