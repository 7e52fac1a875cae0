"""Frame preprocessing for the image encoder: uint8 (B, H, W, 3) -> normalised float (B, crop, crop, 3).

ReWiND's release takes the centre 224x224 crop of the 640x480 render **without resizing** and scales
pixels to [-1, 1] (``Normalize(0.5, 0.5)``); ImageNet mean/std is the option DINOv2 itself was trained with.
Everything here is traceable, so it fuses into the jitted encoder call.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
NORMALIZATIONS = ("release", "imagenet")


@dataclasses.dataclass(frozen=True)
class Preprocess:
    """crop: side of the centre square crop in pixels (frames must be at least this large; no resize).
    normalization: "release" (x/255 * 2 - 1, range [-1, 1]) or "imagenet" ((x/255 - mean) / std)."""

    crop: int = 224
    normalization: str = "release"

    def __post_init__(self):
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"Preprocess.normalization is {self.normalization!r}, expected one of {NORMALIZATIONS}")
        if self.crop <= 0:
            raise ValueError(f"Preprocess.crop must be positive, got {self.crop}")

    def describe(self) -> dict[str, Any]:
        """JSON-able record for store metadata."""
        return {"crop": self.crop, "resize": None, "normalization": self.normalization,
                **({"mean": IMAGENET_MEAN, "std": IMAGENET_STD} if self.normalization == "imagenet"
                   else {"mean": (0.5, 0.5, 0.5), "std": (0.5, 0.5, 0.5)})}

    def __call__(self, frames, dtype=jnp.float32):
        """(B, H, W, 3) uint8 -> (B, crop, crop, 3) ``dtype``."""
        return preprocess_frames(frames, self.crop, self.normalization, dtype)


def crop_offsets(h: int, w: int, crop: int) -> tuple[int, int]:
    """Top/left of the centre crop, rounded as torchvision's CenterCrop (480x640 -> 128, 208)."""
    if h < crop or w < crop:
        raise ValueError(f"frames of {h}x{w} are smaller than the {crop}x{crop} centre crop (no resize is done)")
    return int(round((h - crop) / 2.0)), int(round((w - crop) / 2.0))


def center_crop(frames, crop: int = 224):
    """(B, H, W, C) -> (B, crop, crop, C), numpy or jax."""
    if frames.ndim != 4:
        raise ValueError(f"expected frames (B, H, W, C), got shape {frames.shape}")
    top, left = crop_offsets(frames.shape[1], frames.shape[2], crop)
    return frames[:, top:top + crop, left:left + crop]


def normalize(frames, normalization: str = "release", dtype=jnp.float32):
    """uint8 (..., 3) -> float ``dtype`` per the named normalisation (computed in float32)."""
    x = jnp.asarray(frames).astype(jnp.float32) / 255.0
    if normalization == "release":
        x = x * 2.0 - 1.0
    elif normalization == "imagenet":
        x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
    else:
        raise ValueError(f"normalization is {normalization!r}, expected one of {NORMALIZATIONS}")
    return x.astype(dtype)


def preprocess_frames(frames, crop: int = 224, normalization: str = "release", dtype=jnp.float32):
    """uint8 (B, H, W, 3) -> centre-cropped, normalised (B, crop, crop, 3) ``dtype``."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"expected frames (B, H, W, 3), got shape {frames.shape}")
    if frames.dtype != jnp.uint8:
        raise ValueError(f"expected uint8 frames, got {frames.dtype}")
    return normalize(center_crop(frames, crop), normalization, dtype)
