"""Training-time image augmentation: what pi0's own training does to every image it sees.

openpi's ``preprocess_observation(train=True)`` gives each image of each row its own random draw: a crop of
95% of each side resized back, a rotation of up to 5 degrees (static cameras only: a wrist camera moves
with the gripper, so its framing carries the grasp), and a colour jitter of brightness, contrast and
saturation (every camera). Without it a policy trained on a few demonstrations can key on exact pixel
positions of its training layouts. Off by default in the simulation presets (their recorded runs trained
without it); the ``pi0`` preset has it on. Images stay (B, 3, S, S) floats in [-1, 1]; draws come from
torch's generator, so a resumed run augments as the uninterrupted one did.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from traj2action import constants as C

from .config import AugmentConfig

# ITU-R BT.601 luma weights: the grey a saturation of zero blends towards.
LUMA = (0.299, 0.587, 0.114)


def augment_batch(batch: Mapping[str, Any], cfg: AugmentConfig) -> dict[str, Any]:
    """``batch`` with every ``observation.images.*`` tensor augmented per row (nothing else changes)."""
    out = dict(batch)
    for key, value in batch.items():
        if key.startswith(C.IMAGE_PREFIX) and torch.is_tensor(value):
            camera = key[len(C.IMAGE_PREFIX) :]
            out[key] = augment_images(value, cfg, geometric=camera not in cfg.wrist_cameras)
    return out


def augment_images(images: Tensor, cfg: AugmentConfig, geometric: bool = True) -> Tensor:
    """(B, 3, S, S) in [-1, 1] -> the same, each row cropped, rotated (if ``geometric``) and jittered."""
    x = images.float() * 0.5 + 0.5  # [0, 1]
    if geometric and (cfg.crop_scale < 1.0 or cfg.rotate_deg > 0.0):
        x = crop_and_rotate(x, cfg.crop_scale, cfg.rotate_deg)
    x = color_jitter(x, cfg.brightness, cfg.contrast, cfg.saturation)
    return (x * 2.0 - 1.0).to(images.dtype)


def crop_and_rotate(x: Tensor, scale: float, max_deg: float) -> Tensor:
    """(B, 3, H, W) in [0, 1]: a random square crop of ``scale`` of each side (anywhere inside the image),
    resized back to full size and turned by a uniform angle in [-max_deg, max_deg] about its centre; what
    the turn brings in from outside the image is black. One bilinear resample."""
    b = x.shape[0]
    angle = (torch.rand(b, device=x.device) * 2.0 - 1.0) * math.radians(max_deg)
    shift = (torch.rand(b, 2, device=x.device) * 2.0 - 1.0) * (1.0 - scale)  # crop centre, [-1, 1] units
    cos, sin = torch.cos(angle) * scale, torch.sin(angle) * scale
    theta = torch.stack(
        [torch.stack([cos, -sin, shift[:, 0]], -1), torch.stack([sin, cos, shift[:, 1]], -1)], 1
    )  # (B, 2, 3): output pixel -> input pixel, normalised coordinates
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def color_jitter(x: Tensor, brightness: float, contrast: float, saturation: float) -> Tensor:
    """(B, 3, H, W) in [0, 1]: brightness scaled, contrast and saturation blended towards the image's mean
    grey and its own grey by factors uniform in [1 - a, 1 + a] (a row each), clipped to [0, 1] after each."""
    b = x.shape[0]
    luma = torch.tensor(LUMA, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)

    def factor(a: float) -> Tensor:
        return 1.0 + (torch.rand(b, 1, 1, 1, device=x.device) * 2.0 - 1.0) * a

    if brightness > 0:
        x = (x * factor(brightness)).clamp(0.0, 1.0)
    if contrast > 0:
        mean = (x * luma).sum(1, keepdim=True).mean((2, 3), keepdim=True)
        x = (mean + (x - mean) * factor(contrast)).clamp(0.0, 1.0)
    if saturation > 0:
        grey = (x * luma).sum(1, keepdim=True)
        x = (grey + (x - grey) * factor(saturation)).clamp(0.0, 1.0)
    return x
