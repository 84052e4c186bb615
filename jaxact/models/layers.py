"""Transformer building blocks shared by ACT and the ViT backbone (pre-norm, Flax linen).

Every module takes a compute `dtype` (float32 or bfloat16) while its parameters stay float32,
which is what `--precision bf16` means: bf16 matmuls, fp32 master weights and optimizer state.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class Attention(nn.Module):
    """Multi-head attention; `mask` is boolean, broadcastable to (B, heads, T, S), True = attend."""

    dim: int
    heads: int
    dtype: jnp.dtype = jnp.float32
    use_bias: bool = True

    @nn.compact
    def __call__(self, x, kv=None, mask=None):
        kv = x if kv is None else kv
        if self.dim % self.heads:
            raise ValueError(f"attention dim {self.dim} is not divisible by {self.heads} heads")
        head_dim = self.dim // self.heads

        def proj(name, inp):
            y = nn.Dense(self.dim, dtype=self.dtype, use_bias=self.use_bias, name=name)(inp)
            return y.reshape(*inp.shape[:-1], self.heads, head_dim)

        q, k, v = proj("query", x), proj("key", kv), proj("value", kv)
        out = jax.nn.dot_product_attention(q, k, v, mask=mask)
        out = out.reshape(*x.shape[:-1], self.dim)
        return nn.Dense(self.dim, dtype=self.dtype, name="out")(out)


class FeedForward(nn.Module):
    dim: int
    hidden: int
    dtype: jnp.dtype = jnp.float32
    activation: str = "relu"

    @nn.compact
    def __call__(self, x, deterministic: bool = True, dropout: float = 0.0):
        act = {"relu": nn.relu, "gelu": lambda y: nn.gelu(y, approximate=False)}[self.activation]
        h = act(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        h = nn.Dropout(dropout)(h, deterministic=deterministic)
        return nn.Dense(self.dim, dtype=self.dtype, name="fc2")(h)


class EncoderLayer(nn.Module):
    dim: int
    heads: int
    ff: int
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask=None, deterministic: bool = True):
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=deterministic)  # noqa: E731
        h = nn.LayerNorm(dtype=self.dtype, name="norm1")(x)
        x = x + drop(Attention(self.dim, self.heads, self.dtype, name="attention")(h, mask=mask))
        h = nn.LayerNorm(dtype=self.dtype, name="norm2")(x)
        return x + drop(
            FeedForward(self.dim, self.ff, self.dtype, name="mlp")(h, deterministic, self.dropout)
        )


class DecoderLayer(nn.Module):
    dim: int
    heads: int
    ff: int
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, memory, memory_mask=None, deterministic: bool = True):
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=deterministic)  # noqa: E731
        h = nn.LayerNorm(dtype=self.dtype, name="norm1")(x)
        x = x + drop(Attention(self.dim, self.heads, self.dtype, name="self_attention")(h))
        h = nn.LayerNorm(dtype=self.dtype, name="norm2")(x)
        x = x + drop(
            Attention(self.dim, self.heads, self.dtype, name="cross_attention")(
                h, memory, mask=memory_mask
            )
        )
        h = nn.LayerNorm(dtype=self.dtype, name="norm3")(x)
        return x + drop(
            FeedForward(self.dim, self.ff, self.dtype, name="mlp")(h, deterministic, self.dropout)
        )


def sinusoidal_1d(length: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """(length, dim) sin/cos table (the Transformer's); a static constant, built at trace time."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    freq = temperature ** (-np.arange(0, dim, 2, dtype=np.float64) / dim)
    table = np.zeros((length, dim))
    table[:, 0::2] = np.sin(pos * freq)
    table[:, 1::2] = np.cos(pos * freq[: dim // 2])
    return table.astype(np.float32)


def sinusoidal_2d(height: int, width: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """(height, width, dim) 2-D positions as in DETR/ACT: half the channels encode the row
    (y), half the column (x), each a 1-D sin/cos table of normalised coordinates."""
    if dim % 4:
        raise ValueError(f"2-D sinusoidal positions need dim divisible by 4, got {dim}")
    half = dim // 2
    scale = 2 * math.pi
    y = (np.arange(1, height + 1) / height) * scale
    x = (np.arange(1, width + 1) / width) * scale
    freq = temperature ** (2 * (np.arange(half) // 2) / half)

    def enc(coord):
        v = coord[:, None] / freq
        return np.stack([np.sin(v[:, 0::2]), np.cos(v[:, 1::2])], axis=2).reshape(len(coord), -1)

    ey, ex = enc(y), enc(x)  # (H, half), (W, half)
    table = np.concatenate(
        [np.broadcast_to(ey[:, None], (height, width, half)),
         np.broadcast_to(ex[None, :], (height, width, half))],
        axis=-1,
    )
    return table.astype(np.float32)
