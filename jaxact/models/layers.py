"""Transformer building blocks shared by ACT and the ViT backbone (pre-norm, Flax linen).

Every module takes a compute `dtype` (float32 or bfloat16) while its parameters stay float32,
which is what `--precision bf16` means: bf16 matmuls, fp32 master weights and optimizer state.

Speed paths (issue 15). How attention and dropout run is chosen at trace time; what the model
computes (parameters, layer order, norms, epsilons) is the same on every path:

- attention: "cudnn" (cuDNN's fused flash attention; padded keys through
  `key_value_seq_lengths`, odd sequence lengths padded to even) where it can run -- a CUDA
  GPU, bf16/fp16 inputs, a head dim that is a multiple of 8 and at most 128 -- else "xla"
  (boolean masks, XLA's unfused softmax: CPU, fp32, export). "xla_seqlen" is the cuDNN
  branch's masking and padding through XLA (a CPU stand-in for tests).
  `JAXACT_ATTENTION=auto|xla|cudnn|xla_seqlen` or `speed_paths(attention=...)`.
- dropout: "packed" (default) draws the keep mask from the caller's threefry key with one
  threefry hash per FOUR activations (the two 32-bit words of a hash split into four 16-bit
  lanes, each compared with round(rate * 2**16)); "flax" is flax's `nn.Dropout`, one hash per
  activation. Same keep probability to within 2**-17; the mask is a counter-based hash of the
  element's index (like jax's partitionable threefry), so it is the same however the batch is
  sharded: `python -m jaxact.train` at dropout 0.1 on 8 CPU devices gave the 1-device losses
  to 2e-7 over 6 steps (benchmarks/RESULTS.md, 2026-12-15 evening).
  `JAXACT_DROPOUT=packed|flax` or `speed_paths(dropout=...)`.
- max-pool (the ResNet18 stem's): "reduce_window" (default: flax's `nn.max_pool`) or "slices"
  (shifted strided slices, the same values and gradient; `jaxact.models.pooling`).
  `JAXACT_MAX_POOL=reduce_window|slices` or `speed_paths(max_pool=...)`.

The choice is read when a function is traced: set it before the first call of a jitted step
(`jax.jit` caches traces; a changed setting needs a fresh jitted function).
"""

from __future__ import annotations

import contextlib
import math
import os
import warnings

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ATTENTION_CHOICES = ("auto", "xla", "cudnn", "xla_seqlen")
DROPOUT_CHOICES = ("packed", "flax")
MAX_POOL_CHOICES = ("reduce_window", "slices")
_OVERRIDES: dict[str, str] = {}


def _setting(name: str, env: str, choices: tuple[str, ...], default: str) -> str:
    value = _OVERRIDES.get(name) or os.environ.get(env, "").strip().lower() or default
    if value not in choices:
        raise ValueError(f"{env}={value!r}: expected one of {list(choices)}")
    return value


@contextlib.contextmanager
def speed_paths(attention: str | None = None, dropout: str | None = None,
                max_pool: str | None = None):
    """Force the attention / dropout / max-pool paths for the functions traced inside (tests,
    FLOP counting, export): e.g. `with speed_paths(attention="xla"): jax.make_jaxpr(f)(...)`."""
    wanted = (("attention", attention, ATTENTION_CHOICES), ("dropout", dropout, DROPOUT_CHOICES),
              ("max_pool", max_pool, MAX_POOL_CHOICES))
    for name, value, choices in wanted:
        if value is not None and value not in choices:
            raise ValueError(f"speed_paths({name}={value!r}): expected one of {list(choices)}")
    saved = dict(_OVERRIDES)
    _OVERRIDES.update({name: value for name, value, _ in wanted if value})
    try:
        yield
    finally:
        _OVERRIDES.clear()
        _OVERRIDES.update(saved)


def dropout_path() -> str:
    return _setting("dropout", "JAXACT_DROPOUT", DROPOUT_CHOICES, "packed")


def max_pool_path() -> str:
    return _setting("max_pool", "JAXACT_MAX_POOL", MAX_POOL_CHOICES, "reduce_window")


def _cuda_compute_capability(backend: str | None) -> tuple[int, int] | None:
    if (backend or jax.default_backend()) != "gpu":
        return None
    try:
        major, minor = str(jax.devices("gpu")[0].compute_capability).split(".")[:2]
        return int(major), int(minor)
    except (AttributeError, ValueError, RuntimeError):  # ROCm ("gfx90a") or no device
        return None


def cudnn_attention_supported(dtype, head_dim: int, backend: str | None = None,
                              compute_capability: tuple[int, int] | None = None) -> bool:
    """Can cuDNN's fused attention run here? bf16/fp16 inputs, a head dim that is a multiple
    of 8 and <= 128 (256 from Hopper on; 128 keeps one rule), an NVIDIA GPU of compute
    capability >= 8.0 (flash attention). `backend`/`compute_capability` default to this
    process's first GPU (given, they let a CPU test the rule)."""
    cc = compute_capability if compute_capability is not None else _cuda_compute_capability(
        backend)
    return (cc is not None and cc >= (8, 0)
            and jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
            and head_dim % 8 == 0 and head_dim <= 128)


def attention_path(dtype, head_dim: int, backend: str | None = None,
                   compute_capability: tuple[int, int] | None = None) -> str:
    """The attention implementation a call traced now uses: "xla", "cudnn" or "xla_seqlen"."""
    choice = _setting("attention", "JAXACT_ATTENTION", ATTENTION_CHOICES, "auto")
    if choice == "auto":
        ok = cudnn_attention_supported(dtype, head_dim, backend, compute_capability)
        return "cudnn" if ok else "xla"
    return choice


def attend(q, k, v, mask=None, kv_lengths=None, path: str = "xla"):
    """softmax(q k^T / sqrt(d)) v over (B, T, N, H) queries and (B, S, N, H) keys/values.

    "xla" reads `mask` (bool, broadcastable to (B, N, T, S), True = attend); "cudnn" and
    "xla_seqlen" read `kv_lengths` (int32 (B,): the first kv_lengths[b] keys are real, the rest
    padding; cuDNN takes a boolean mask only as an additive bias, which costs more). Where both
    are given they must say the same thing."""
    if path == "xla":
        return jax.nn.dot_product_attention(q, k, v, mask=mask)
    if path not in ("cudnn", "xla_seqlen"):
        raise ValueError(f"attention path {path!r}: expected one of {ATTENTION_CHOICES[1:]}")
    if mask is not None and kv_lengths is None:
        raise ValueError(f"attention path {path!r} takes padding as kv_lengths, not a mask")
    # jax (0.10.2 and 0.11.2) hands cuDNN's flash-attention check a placeholder bias when
    # training, so its "lengths must be even with a bias" rule refuses every odd length:
    # the paper's ResNet18 step (149 memory tokens) fell back to XLA on the H100
    # (benchmarks/RESULTS.md, 2026-12-22). One padded key (masked through kv_lengths) and one
    # padded query (sliced off) make both lengths even; the result is the same.
    t, s = q.shape[-3], k.shape[-3]
    if s % 2:
        if kv_lengths is None:
            kv_lengths = jnp.full(k.shape[:-3], s, jnp.int32)
        k, v = _pad_one(k), _pad_one(v)
    out = jax.nn.dot_product_attention(
        _pad_one(q) if t % 2 else q, k, v, key_value_seq_lengths=kv_lengths,
        implementation="cudnn" if path == "cudnn" else "xla")
    return out[..., :t, :, :]


def _pad_one(x):
    """One zero row appended along the sequence axis of a (..., T, N, H) array."""
    return jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [(0, 1), (0, 0), (0, 0)])


_CUDNN_FALLBACKS: set[str] = set()


def cudnn_fallbacks() -> list[str]:
    """The cuDNN refusals this process met (each then ran on XLA's path), for benchmarks."""
    return sorted(_CUDNN_FALLBACKS)


class Attention(nn.Module):
    """Multi-head attention. `mask` is boolean, broadcastable to (B, heads, T, S), True =
    attend; `kv_lengths` (int32 (B,)) says the same for padding at the END of the keys and lets
    the fused cuDNN kernel run (a mask alone keeps the XLA path)."""

    dim: int
    heads: int
    dtype: jnp.dtype = jnp.float32
    use_bias: bool = True

    @nn.compact
    def __call__(self, x, kv=None, mask=None, kv_lengths=None):
        kv = x if kv is None else kv
        if self.dim % self.heads:
            raise ValueError(f"attention dim {self.dim} is not divisible by {self.heads} heads")
        head_dim = self.dim // self.heads

        def proj(name, inp):
            y = nn.Dense(self.dim, dtype=self.dtype, use_bias=self.use_bias, name=name)(inp)
            return y.reshape(*inp.shape[:-1], self.heads, head_dim)

        q, k, v = proj("query", x), proj("key", kv), proj("value", kv)
        path = attention_path(q.dtype, head_dim)
        if mask is not None and kv_lengths is None:
            path = "xla"
        try:
            out = attend(q, k, v, mask, kv_lengths, path)
        except (NotImplementedError, RuntimeError) as e:  # cuDNN refused: XLA computes the same
            if isinstance(e, RuntimeError) and "cudnn" not in str(e).lower():
                raise
            why = f"q {q.shape} k {k.shape}: {e}"
            if why not in _CUDNN_FALLBACKS:
                _CUDNN_FALLBACKS.add(why)
                warnings.warn(f"cuDNN attention unavailable ({why}); using XLA's", stacklevel=2)
            out = attend(q, k, v, mask, None if mask is not None else kv_lengths,
                         "xla" if mask is not None or kv_lengths is None else "xla_seqlen")
        out = out.reshape(*x.shape[:-1], self.dim)
        return nn.Dense(self.dim, dtype=self.dtype, name="out")(out)


def dropout_keep_mask(key, shape: tuple[int, ...], rate: float):
    """Boolean keep mask, P(keep) = 1 - round(rate * 2**16) / 2**16, from one threefry2x32 hash
    per four elements along the last axis: the hash of counter c gives two 32-bit words = four
    16-bit lanes, elements 4j..4j+3 of that row. The counter is the (row, j) position's index,
    like jax's partitionable threefry, so the mask does not depend on how the array is sharded
    and is the same on every backend. A non-threefry key, or a last axis not divisible by 4,
    takes one `jax.random.bits` word per element instead."""
    shape = tuple(int(d) for d in shape)
    threshold = np.uint32(min(round(rate * 65536), 65536))
    key_data = key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        impl = str(jax.random.key_impl(key))
        key_data = jax.random.key_data(key) if "threefry2x32" in impl else None
    threefry2x32_p = _threefry_primitive()
    if (key_data is None or threefry2x32_p is None or not shape or shape[-1] % 4
            or math.prod(shape) // 4 >= 2**32):
        return (jax.random.bits(key, shape, jnp.uint32) >> 16) >= threshold
    packed = (*shape[:-1], shape[-1] // 4)
    strides = np.cumprod((1, *packed[::-1]))[::-1][1:]  # row-major strides of `packed`
    counter = sum(jax.lax.broadcasted_iota(jnp.uint32, packed, d) * np.uint32(st)
                  for d, st in enumerate(strides))
    hi, lo = threefry2x32_p.bind(key_data[0], key_data[1], jnp.zeros_like(counter), counter)
    low16 = np.uint32(0xFFFF)
    lanes = jnp.stack([hi & low16, hi >> 16, lo & low16, lo >> 16], axis=-1)
    return (lanes >= threshold).reshape(shape)


def _threefry_primitive():
    """jax's threefry2x32 primitive (public in jax.extend.random), or None if this jax has
    moved it (the mask then takes one `jax.random.bits` word per element)."""
    try:
        from jax.extend.random import threefry2x32_p
    except ImportError:
        return None
    return threefry2x32_p


class PackedDropout(nn.Module):
    """Inverted dropout like flax's `nn.Dropout` (keep with 1 - rate, scale by 1 / (1 - rate)),
    with the keep mask of `dropout_keep_mask` (a quarter of the hashing)."""

    rate: float

    @nn.compact
    def __call__(self, x, deterministic: bool):
        if deterministic or self.rate == 0.0:
            return x
        if self.rate == 1.0:
            return jnp.zeros_like(x)
        keep = dropout_keep_mask(self.make_rng("dropout"), x.shape, self.rate)
        return jax.lax.select(keep, x / (1.0 - self.rate), jnp.zeros_like(x))


def apply_dropout(x, rate: float, deterministic: bool):
    """Dropout inside a compact module's method, on the path `dropout_path()` picks ("flax"
    creates the same `nn.Dropout` submodules the model had before issue 15)."""
    if dropout_path() == "flax":
        return nn.Dropout(rate)(x, deterministic=deterministic)
    return PackedDropout(rate)(x, deterministic)


class FeedForward(nn.Module):
    dim: int
    hidden: int
    dtype: jnp.dtype = jnp.float32
    activation: str = "relu"

    @nn.compact
    def __call__(self, x, deterministic: bool = True, dropout: float = 0.0):
        act = {"relu": nn.relu, "gelu": lambda y: nn.gelu(y, approximate=False)}[self.activation]
        h = act(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        h = apply_dropout(h, dropout, deterministic)
        return nn.Dense(self.dim, dtype=self.dtype, name="fc2")(h)


class EncoderLayer(nn.Module):
    dim: int
    heads: int
    ff: int
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, mask=None, deterministic: bool = True, kv_lengths=None):
        drop = lambda y: apply_dropout(y, self.dropout, deterministic)  # noqa: E731
        h = nn.LayerNorm(dtype=self.dtype, name="norm1")(x)
        x = x + drop(Attention(self.dim, self.heads, self.dtype, name="attention")(
            h, mask=mask, kv_lengths=kv_lengths))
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
        drop = lambda y: apply_dropout(y, self.dropout, deterministic)  # noqa: E731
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
