"""Image augmentation as pure JAX functions (run inside the jitted batch function).

Every image of the batch (each sample and camera) draws its own parameters from one key, so a
batch is a pure function of (seed, step). Inputs and outputs are uint8 RGB (..., H, W, 3).

  - shift:  random translation by up to `shift` pixels, edges replicated (DrQ-style pad + crop)
  - crop:   random crop keeping a side fraction in [crop, 1], resized back to H x W (bilinear)
  - brightness / contrast / saturation: multiplicative factors drawn from [1 - v, 1 + v]
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp

_LUMA = jnp.asarray([0.299, 0.587, 0.114], jnp.float32)


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    shift: int = 0
    crop: float = 1.0
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0

    def __post_init__(self) -> None:
        if self.shift < 0:
            raise ValueError(f"augment: shift must be >= 0 pixels, got {self.shift}")
        if not 0 < self.crop <= 1:
            raise ValueError(f"augment: crop must be a side fraction in (0, 1], got {self.crop}")
        for name in ("brightness", "contrast", "saturation"):
            v = getattr(self, name)
            if not 0 <= v < 1:
                raise ValueError(f"augment: {name} must be in [0, 1), got {v}")

    @property
    def active(self) -> bool:
        return bool(self.shift or self.crop < 1 or self.brightness or self.contrast or self.saturation)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def make(cls, cfg: "AugmentConfig | Mapping[str, Any] | None") -> "AugmentConfig | None":
        if cfg is None or isinstance(cfg, cls):
            return cfg
        unknown = sorted(set(cfg) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(
                f"augment: unknown options {unknown} (expected "
                f"{[f.name for f in dataclasses.fields(cls)]})"
            )
        return cls(**cfg)


def _shift(img, key, pixels: int):
    h, w = img.shape[:2]
    padded = jnp.pad(img, ((pixels, pixels), (pixels, pixels), (0, 0)), mode="edge")
    dy, dx = jax.random.randint(key, (2,), 0, 2 * pixels + 1)
    return jax.lax.dynamic_slice(padded, (dy, dx, 0), (h, w, img.shape[2]))


def _crop_resize(img, key, min_side: float):
    h, w = img.shape[:2]
    k1, k2 = jax.random.split(key)
    side = jax.random.uniform(k1, (), minval=min_side, maxval=1.0)
    origin = jax.random.uniform(k2, (2,)) * (1 - side) * jnp.asarray([h, w], jnp.float32)
    scale = jnp.full((2,), 1.0 / side)
    # scale_and_translate maps input coordinate x to x * scale + translation.
    return jax.image.scale_and_translate(
        img, (h, w, img.shape[2]), (0, 1), scale, -origin * scale, method="linear", antialias=False
    )


def _colour(img, key, cfg: AugmentConfig):
    kb, kc, ks = jax.random.split(key, 3)

    def factor(k, v):
        return jax.random.uniform(k, (), minval=1 - v, maxval=1 + v)

    if cfg.brightness:
        img = img * factor(kb, cfg.brightness)
    if cfg.contrast:
        mean = jnp.mean(img @ _LUMA)
        img = (img - mean) * factor(kc, cfg.contrast) + mean
    if cfg.saturation:
        grey = (img @ _LUMA)[..., None]
        img = (img - grey) * factor(ks, cfg.saturation) + grey
    return img


def augment_image(img, key, cfg: AugmentConfig):
    """One (H, W, 3) uint8 image -> augmented (H, W, 3) uint8."""
    k_shift, k_crop, k_col = jax.random.split(key, 3)
    x = img.astype(jnp.float32)
    if cfg.crop < 1:
        x = _crop_resize(x, k_crop, cfg.crop)
    if cfg.shift:
        x = _shift(x, k_shift, cfg.shift)
    if cfg.brightness or cfg.contrast or cfg.saturation:
        x = _colour(x, k_col, cfg)
    return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


def share_keys(key, total: int, first: int, count: int):
    """The keys of rows first..first+count-1 of split(key, total), so that a process building
    only its share of a batch draws what those rows draw in the whole batch."""
    return jax.random.split(key, total)[first:first + count]


def augment_images(images, key, cfg: AugmentConfig | None, rows: tuple[int, int] | None = None):
    """(..., H, W, 3) uint8 -> same shape, every leading index augmented independently.

    `rows` = (first, total): `images` are rows first.. of a batch of `total` rows along the
    first axis (one process's share of a global batch); each image then draws exactly the
    parameters it would draw in the whole batch."""
    if cfg is None or not cfg.active:
        return images
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    first, total = rows if rows is not None else (0, lead[0] if lead else 1)
    per_row = flat.shape[0] // max(lead[0], 1) if lead else 1
    keys = share_keys(key, total * per_row, first * per_row, flat.shape[0])
    out = jax.vmap(lambda im, k: augment_image(im, k, cfg))(flat, keys)
    return out.reshape(*lead, *images.shape[-3:])
