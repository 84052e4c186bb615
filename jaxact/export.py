"""Export a trained ACT for the robot's computer: float32 weights for jaxact.numpy_policy.

`inference_weights` is what the numpy forward pass reads: the Flax params flattened to
"module/sub/param" keys (the CVAE encoder's, unused at inference, left out) plus the constant
tables the JAX model builds at trace time, computed here by the JAX model's own functions.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.models import ACTConfig, backbone_features
from jaxact.models.backbones import interpolate_positions
from jaxact.models.layers import sinusoidal_2d
from jaxact.numpy_policy import IMAGE_POSITIONS_KEY, VIT_POSITIONS_KEY

# Params that only the CVAE encoder (training) reads.
TRAINING_ONLY_PREFIXES = ("cvae_", "latent_head")


def flatten_params(params: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """A Flax param tree -> {"backbone/conv0/kernel": float32 array, ...}."""
    out: dict[str, np.ndarray] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        key = "/".join(str(getattr(k, "key", k)) for k in path)
        arr = np.asarray(jax.device_get(leaf))
        if not np.issubdtype(arr.dtype, np.floating):
            raise TypeError(f"param {key!r} has dtype {arr.dtype}; expected a float array")
        out[key] = arr.astype(np.float32)
    return out


def feature_shape(cfg: ACTConfig, params, image_size: tuple[int, int]) -> tuple[int, int, int]:
    """(h, w, C) of the backbone's feature map for images of `image_size` (H, W)."""
    h, w = (int(v) for v in image_size)
    images = jax.ShapeDtypeStruct((1, cfg.n_cameras, h, w, 3), jnp.uint8)
    out = jax.eval_shape(lambda p, im: backbone_features(cfg, p, im), params, images)
    return tuple(int(v) for v in out.shape[2:])


def inference_weights(params, cfg: ACTConfig, image_size: tuple[int, int]) -> dict[str, np.ndarray]:
    """The weights `numpy_policy.forward` reads for images of `image_size` (H, W)."""
    flat = {k: v for k, v in flatten_params(params).items()
            if not k.startswith(TRAINING_ONLY_PREFIXES)}
    fh, fw, _ = feature_shape(cfg, params, image_size)
    flat[IMAGE_POSITIONS_KEY] = np.asarray(sinusoidal_2d(fh, fw, cfg.hidden), np.float32)
    if cfg.backbone == "vit_s14":
        pos = params["backbone"]["embeddings"]["position_embeddings"]
        with jax.default_matmul_precision("highest"):
            table = interpolate_positions(jnp.asarray(pos, jnp.float32), fh, fw)
        flat[VIT_POSITIONS_KEY] = np.asarray(table, np.float32)
    return flat


def config_dict(cfg: ACTConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
