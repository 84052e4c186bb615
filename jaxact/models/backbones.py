"""Vision backbones, shared across cameras: images (N, H, W, 3) float -> features (N, h, w, C).

- `SmallCNN`: a few strided convs, for CPU-sized runs.
- `ResNet18`: the torchvision layout, trained from scratch. GroupNorm (32 groups) replaces
  BatchNorm: it has no batch statistics, so a data-parallel step is independent of how the batch
  is split over devices (the 8-device run matches the 1-device one) and there is no mutable
  state to carry through training, checkpoints and export.
- `ResNet18` without the stem's max-pool (`resnet18_s16`): the same weights, output stride 16
  instead of 32. At 64x64 a camera gives 4x4 feature cells instead of 2x2 (each cell ~16 px
  instead of ~32, ~18 cm of the shelf at 0.6 m): finer tokens for the transformer to read where
  things are, at ~4x the backbone's FLOPs after the stem.
- `DinoV2`: ViT-S/14 with the DINOv2-small architecture (patch 14, dim 384, 12 layers, 6 heads,
  LayerScale, no registers). Parameter names mirror the HF `facebook/dinov2-small` layout so
  `load_dinov2_safetensors` is a table lookup; positions are interpolated to the image's patch
  grid with bicubic resampling (PyTorch's: A = -0.75, align_corners=False, no antialias), as
  DINOv2 does.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxact.models.layers import Attention
from jaxact.models.pooling import max_pool

from jaxact.transforms import IMAGENET_MEAN, IMAGENET_STD, imagenet_normalize  # noqa: E402,F401
BACKBONES = ("small_cnn", "resnet18", "resnet18_s16", "vit_s14")


class SmallCNN(nn.Module):
    widths: tuple[int, ...] = (32, 64, 128)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        for i, w in enumerate(self.widths):
            x = nn.Conv(w, (3, 3), strides=(2, 2), dtype=self.dtype, name=f"conv{i}")(x)
            x = nn.GroupNorm(num_groups=min(8, w), dtype=self.dtype, name=f"norm{i}")(x)
            x = nn.relu(x)
        return x


class BasicBlock(nn.Module):
    width: int
    stride: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        norm = functools.partial(nn.GroupNorm, num_groups=32, dtype=self.dtype)
        s = (self.stride, self.stride)
        h = nn.Conv(self.width, (3, 3), s, use_bias=False, dtype=self.dtype, name="conv1")(x)
        h = nn.relu(norm(name="norm1")(h))
        h = nn.Conv(self.width, (3, 3), use_bias=False, dtype=self.dtype, name="conv2")(h)
        # Zero-init the last norm's scale: each block starts as the identity (Goyal et al.).
        h = norm(name="norm2", scale_init=nn.initializers.zeros)(h)
        if self.stride != 1 or x.shape[-1] != self.width:
            x = nn.Conv(self.width, (1, 1), s, use_bias=False, dtype=self.dtype, name="down")(x)
            x = norm(name="down_norm")(x)
        return nn.relu(x + h)


class ResNet18(nn.Module):
    dtype: Any = jnp.float32
    max_pool: bool = True  # False: output stride 16 (`resnet18_s16`)

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(64, (7, 7), (2, 2), padding=3, use_bias=False, dtype=self.dtype, name="stem")(x)
        x = nn.relu(nn.GroupNorm(num_groups=32, dtype=self.dtype, name="stem_norm")(x))
        if self.max_pool:
            x = max_pool(x, (3, 3), (2, 2))  # SAME padding; the path: models.pooling
        for stage, width in enumerate((64, 128, 256, 512)):
            for block in range(2):
                stride = 2 if stage > 0 and block == 0 else 1
                x = BasicBlock(width, stride, self.dtype, name=f"layer{stage + 1}_{block}")(x)
        return x


# ----------------------------------------------------------------------------- DINOv2 ViT-S/14

def _cubic_weights(t: float, a: float = -0.75) -> list[float]:
    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    return [far(t + 1), near(t), near(1 - t), far(2 - t)]


def bicubic_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) matrix of PyTorch's 1-D bicubic resize (align_corners=False, border
    clamped); applying it along both axes is `F.interpolate(mode="bicubic")`."""
    m = np.zeros((n_out, n_in), np.float64)
    scale = n_in / n_out
    for i in range(n_out):
        src = (i + 0.5) * scale - 0.5
        f = math.floor(src)
        for k, w in zip(range(-1, 3), _cubic_weights(src - f)):
            m[i, min(max(f + k, 0), n_in - 1)] += w
    return m.astype(np.float32)


def interpolate_positions(pos: jnp.ndarray, grid_h: int, grid_w: int) -> jnp.ndarray:
    """(1, 1 + G*G, D) pretrained positions -> (1, 1 + grid_h*grid_w, D) for the image's grid."""
    n = pos.shape[1] - 1
    g = int(round(math.sqrt(n)))
    if g * g != n:
        raise ValueError(f"position embeddings must cover a square grid, got {n} patches")
    cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
    if (grid_h, grid_w) == (g, g):
        return pos
    grid = patch_pos.reshape(g, g, -1)
    grid = jnp.einsum("ij,jkd->ikd", bicubic_matrix(g, grid_h), grid)
    grid = jnp.einsum("kj,ijd->ikd", bicubic_matrix(g, grid_w), grid)
    return jnp.concatenate([cls_pos, grid.reshape(1, grid_h * grid_w, -1)], axis=1)


class LayerScale(nn.Module):
    dim: int
    init: float = 1.0

    @nn.compact
    def __call__(self, x):
        lam = self.param("lambda1", nn.initializers.constant(self.init), (self.dim,))
        return x * lam.astype(x.dtype)


class Dinov2Layer(nn.Module):
    dim: int
    heads: int
    mlp_ratio: int = 4
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        ln = functools.partial(nn.LayerNorm, epsilon=1e-6, dtype=self.dtype)
        h = Attention(self.dim, self.heads, self.dtype, name="attention")(ln(name="norm1")(x))
        x = x + LayerScale(self.dim, name="layer_scale1")(h)
        h = ln(name="norm2")(x)
        h = nn.gelu(nn.Dense(self.dim * self.mlp_ratio, dtype=self.dtype, name="fc1")(h),
                    approximate=False)
        h = nn.Dense(self.dim, dtype=self.dtype, name="fc2")(h)
        return x + LayerScale(self.dim, name="layer_scale2")(h)


class Dinov2Embeddings(nn.Module):
    dim: int
    patch: int
    pretrained_grid: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.truncated_normal(0.02)
        cls = self.param("cls_token", init, (1, 1, self.dim))
        pos = self.param("position_embeddings", init, (1, 1 + self.pretrained_grid**2, self.dim))
        x = nn.Conv(self.dim, (self.patch, self.patch), (self.patch, self.patch), padding="VALID",
                    dtype=self.dtype, name="projection")(x)
        n, gh, gw, d = x.shape
        x = x.reshape(n, gh * gw, d)
        x = jnp.concatenate([jnp.broadcast_to(cls.astype(x.dtype), (n, 1, d)), x], axis=1)
        return x + interpolate_positions(pos, gh, gw).astype(x.dtype), (gh, gw)


class DinoV2(nn.Module):
    """ViT-S/14 (DINOv2-small). Returns the patch tokens after the final norm, (N, h, w, 384)."""

    dim: int = 384
    depth: int = 12
    heads: int = 6
    patch: int = 14
    pretrained_grid: int = 37  # facebook/dinov2-small: 518² images -> 37² patches (+ cls)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        h, w = x.shape[1:3]
        if h % self.patch or w % self.patch:
            raise ValueError(
                f"ViT-S/14 needs image sides divisible by {self.patch}, got {h}x{w} "
                "(pass --image-size e.g. 224)"
            )
        x, (gh, gw) = Dinov2Embeddings(self.dim, self.patch, self.pretrained_grid, self.dtype,
                                       name="embeddings")(x)
        for i in range(self.depth):
            x = Dinov2Layer(self.dim, self.heads, dtype=self.dtype, name=f"layer_{i}")(x)
        x = nn.LayerNorm(epsilon=1e-6, dtype=self.dtype, name="layernorm")(x)
        return x[:, 1:].reshape(x.shape[0], gh, gw, self.dim)


def make_backbone(name: str, dtype=jnp.float32) -> nn.Module:
    if name == "small_cnn":
        return SmallCNN(dtype=dtype)
    if name == "resnet18":
        return ResNet18(dtype=dtype)
    if name == "resnet18_s16":
        return ResNet18(dtype=dtype, max_pool=False)
    if name == "vit_s14":
        return DinoV2(dtype=dtype)
    raise ValueError(f"unknown backbone {name!r}: expected one of {list(BACKBONES)}")


def preprocess_images(images_uint8: jnp.ndarray, dtype) -> jnp.ndarray:
    """uint8 RGB -> ImageNet-normalised float: the chain's step (`jaxact.transforms`)."""
    return imagenet_normalize(images_uint8, jnp, dtype)


# --------------------------------------------------------------- HF safetensors weight loading

def dinov2_key_map(depth: int = 12) -> dict[tuple[str, ...], tuple[str, str]]:
    """Flax param path (inside the DinoV2 module) -> (HF key, how to convert the tensor).

    Conversions: "linear" (out, in) -> (in, out); "conv" (O, I, kh, kw) -> (kh, kw, I, O);
    "copy" as is.
    """
    table: dict[tuple[str, ...], tuple[str, str]] = {
        ("embeddings", "cls_token"): ("embeddings.cls_token", "copy"),
        ("embeddings", "position_embeddings"): ("embeddings.position_embeddings", "copy"),
        ("embeddings", "projection", "kernel"): (
            "embeddings.patch_embeddings.projection.weight", "conv"),
        ("embeddings", "projection", "bias"): ("embeddings.patch_embeddings.projection.bias", "copy"),
        ("layernorm", "scale"): ("layernorm.weight", "copy"),
        ("layernorm", "bias"): ("layernorm.bias", "copy"),
    }
    for i in range(depth):
        hf, fx = f"encoder.layer.{i}", f"layer_{i}"
        for norm in ("norm1", "norm2"):
            table[(fx, norm, "scale")] = (f"{hf}.{norm}.weight", "copy")
            table[(fx, norm, "bias")] = (f"{hf}.{norm}.bias", "copy")
        for ls in ("layer_scale1", "layer_scale2"):
            table[(fx, ls, "lambda1")] = (f"{hf}.{ls}.lambda1", "copy")
        dense = {
            ("attention", "query"): "attention.attention.query",
            ("attention", "key"): "attention.attention.key",
            ("attention", "value"): "attention.attention.value",
            ("attention", "out"): "attention.output.dense",
            ("fc1",): "mlp.fc1",
            ("fc2",): "mlp.fc2",
        }
        for fpath, hkey in dense.items():
            table[(fx, *fpath, "kernel")] = (f"{hf}.{hkey}.weight", "linear")
            table[(fx, *fpath, "bias")] = (f"{hf}.{hkey}.bias", "copy")
    return table


# Keys of the published checkpoint the forward pass does not use (masked-image pretraining).
_UNUSED_HF_KEYS = ("embeddings.mask_token",)
_HF_PREFIXES = ("", "dinov2.", "backbone.", "model.")


def _convert(t: np.ndarray, how: str) -> np.ndarray:
    if how == "linear":
        return t.T
    if how == "conv":
        return t.transpose(2, 3, 1, 0)
    return t


def load_dinov2_safetensors(path: str, reference_params: dict, depth: int = 12) -> dict:
    """Read a DINOv2-small safetensors file (HF key layout) into the DinoV2 param tree.

    `reference_params` is an initialised DinoV2 param tree: it fixes the expected shapes, and
    every one of its leaves must be found in the file.
    """
    from safetensors.numpy import load_file  # the `vit` extra

    try:
        tensors = load_file(path)
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"{path}: not a readable safetensors file ({e})") from e
    prefix = next((p for p in _HF_PREFIXES if f"{p}embeddings.cls_token" in tensors), None)
    if prefix is None:
        raise ValueError(
            f"{path}: no 'embeddings.cls_token' key (with prefixes {list(_HF_PREFIXES)}); "
            "expected the facebook/dinov2-small layout"
        )
    table = dinov2_key_map(depth)
    flat_ref = {tuple(k.key for k in path_): v for path_, v in
                jax.tree_util.tree_flatten_with_path(reference_params)[0]}
    missing_map = sorted(set(flat_ref) - set(table))
    if missing_map:
        raise ValueError(f"DinoV2 params without an HF key: {missing_map[:5]}")
    out = {}
    used = set()
    for fpath, ref in flat_ref.items():
        key, how = table[fpath]
        full = prefix + key
        if full not in tensors:
            raise ValueError(f"{path}: missing key {full!r} (needed for {'/'.join(fpath)})")
        arr = _convert(np.asarray(tensors[full], np.float32), how)
        if arr.shape != tuple(ref.shape):
            raise ValueError(
                f"{path}: key {full!r} has shape {tensors[full].shape}; expected one that "
                f"converts ({how}) to {tuple(ref.shape)}"
            )
        out[fpath] = arr
        used.add(full)
    unexpected = sorted(
        k for k in tensors if k not in used and k[len(prefix):] not in _UNUSED_HF_KEYS
        and k.startswith(prefix) and not k[len(prefix):].startswith(("pooler", "classifier"))
    )
    if unexpected:
        raise ValueError(f"{path}: unexpected keys for a {depth}-layer DINOv2: {unexpected[:5]}")
    tree: dict = {}
    for fpath, arr in out.items():
        node = tree
        for k in fpath[:-1]:
            node = node.setdefault(k, {})
        node[fpath[-1]] = jnp.asarray(arr)
    return tree
