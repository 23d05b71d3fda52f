"""Frame preprocessing for V-JEPA 2: uint8 HWC -> resize short side -> centre crop -> ImageNet normalisation."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from foresight_pl.errors import DataError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# The hub's eval transform resizes the short side to crop * 256/224 before the centre crop (spec §1.2).
HUB_EVAL_CROP_RATIO = 224 / 256


def resize_and_crop(x: torch.Tensor, size: int, crop_ratio: float = 1.0) -> torch.Tensor:
    """Resize the short side to int(size / crop_ratio) (bilinear, antialiased), centre-crop size x size.

    (B, 3, H, W) float -> (B, 3, size, size). Frames already at size x size with crop_ratio 1 pass unchanged.
    """
    h, w = x.shape[-2:]
    short = int(size / crop_ratio)
    if min(h, w) != short:
        scale = short / min(h, w)
        # The long side follows the reference's int(short * long / short) rounding.
        new_h, new_w = (short, int(w * scale)) if h <= w else (int(h * scale), short)
        x = F.interpolate(x, size=(new_h, new_w), mode="bilinear", align_corners=False, antialias=True)
        h, w = new_h, new_w
    top = (h - size) // 2
    left = (w - size) // 2
    return x[..., top : top + size, left : left + size]


def preprocess_frames(
    frames: torch.Tensor,
    size: int,
    crop_ratio: float = 1.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """uint8 frames (..., H, W, 3) -> normalised float (..., 3, size, size) on `device`.

    Any leading batch dims (e.g. (B, K, H, W, 3)) are kept. The uint8 tensor is moved first, so a GPU gets
    a quarter of the bytes of a float copy.
    """
    if frames.dtype != torch.uint8:
        raise DataError(f"expected uint8 frames (..., H, W, 3), found dtype {frames.dtype}")
    if frames.ndim < 3 or frames.shape[-1] != 3:
        raise DataError(f"expected RGB frames (..., H, W, 3), found shape {tuple(frames.shape)}")
    lead = frames.shape[:-3]
    x = frames.to(device).reshape(-1, *frames.shape[-3:]).permute(0, 3, 1, 2).to(dtype)
    x = resize_and_crop(x, size, crop_ratio)
    mean = torch.tensor(IMAGENET_MEAN, device=x.device, dtype=dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device, dtype=dtype).view(1, 3, 1, 1)
    x = (x / 255.0 - mean) / std
    return x.reshape(*lead, 3, size, size)


class FramePreprocessor:
    """Picklable V-JEPA 2 frame preprocessing for loader workers: uint8 (K, H, W, 3) -> float (K, 3, s, s)."""

    def __init__(self, size: int, crop_ratio: float = 1.0) -> None:
        self.size, self.crop_ratio = size, crop_ratio

    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        return preprocess_frames(torch.from_numpy(np.ascontiguousarray(frames)), self.size, self.crop_ratio)
