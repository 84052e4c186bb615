"""The ACT policy with numpy alone, for the robot's computer: no JAX, no accelerator, no pickle.

```python
policy = NumpyPolicy.load("policy.npz")      # written by `python -m jaxact.export`
policy.reset()                               # the next act() is the first of an episode
targets = policy.act({"state": s, "ft": ft, "images": {cam: uint8 HxWx3}})  # (10,) absolute
```
The same class runs an ONNX export (`policy.onnx`, `--format onnx`) through onnxruntime: only
the network differs, the pre/post-processing around it is this module's for both.

Only the network's inference forward pass is written again here (`forward`), mirroring
jaxact/models/act.py, layers.py and backbones.py with train=False: z = 0, no dropout, the CVAE
encoder skipped. Everything around it (encodings, normalization, episode origins, chunk
execution, temporal ensembling, the safety envelope) is the xp-generic code of jaxact's facts
layer, called with xp=numpy, so acting here cannot drift from acting in JAX.

`forward` reads a flat dict of float32 arrays keyed by the Flax param path
("backbone/conv0/kernel", ...) plus the constant tables the JAX model builds at trace time
(`const/image_positions`: the 2-D sin/cos positions of the image tokens; `const/vit_positions`:
DINOv2's position table interpolated to the image's patch grid). `jaxact.export` writes both,
computed by the JAX model's own functions, so neither table has a second implementation here.

Numerics that must match Flax/XLA (the parity tests pin each):
  - Conv "SAME" padding as lax computes it: out = ceil(in / s), pad_total =
    max((out - 1) * s + k - in, 0), low = pad_total // 2 (asymmetric for stride 2: the extra row
    and column go at the end); the ResNet stem's explicit padding 3; max-pool "SAME" padded with
    -inf.
  - LayerNorm / GroupNorm: Flax's fast variance E[x^2] - E[x]^2 (clipped at 0), statistics in
    float32, epsilon 1e-6 (Flax's default for both; DINOv2 passes 1e-6 explicitly), y = (x -
    mean) * (rsqrt(var + eps) * scale) + bias.
  - Exact GELU, 0.5 x erfc(-x / sqrt 2) as jax.nn.gelu(approximate=False) writes it; numpy has
    no erf, so `gelu` evaluates the normal tail as exp(-a^2 / 2) times a fitted rational in
    float64 (within 6.3e-8 relative of the exact value; `erfc` below, Cephes' rationals, is
    the 1e-15 reference; the tests check both).
  - Softmax in float32 with the row maximum subtracted, as jax.nn.dot_product_attention does;
    its 1/sqrt(head_dim) logit scale is folded into the query projection and the
    normalisation applied after the product with the values (float32 rounding apart, the
    same numbers; `prepare`, `_attend`).
  - Images: the chain's ImageNet scaling (`transforms.imagenet_normalize`, xp=numpy).

Speed (issue 14): `prepare` lays the weights out once, at load time (fused projections, folded
scales, the decoder's input-independent first block), the cameras share one backbone pass, the
convolutions run as im2col + one GEMM in reused work arrays, and reductions over short rows
(numpy's slow case) are GEMVs or ride along in a GEMM; figures in benchmarks/RESULTS.md.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import threading
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from jaxact import encodings, execution, normalize, transforms
from jaxact._files import ZIP_MAGIC, first_bytes
from jaxact.spec import RobotSpec

# Architecture constants of the JAX modules that the weights' shapes do not reveal (tests check
# them against the Flax modules' fields).
SMALL_CNN_MAX_GROUPS = 8  # SmallCNN: GroupNorm(num_groups=min(8, width))
RESNET_GROUPS = 32
RESNET_STAGES = (64, 128, 256, 512)
VIT_HEADS = 6
VIT_PATCH = 14
NORM_EPS = 1e-6

IMAGE_POSITIONS_KEY = "const/image_positions"
VIT_POSITIONS_KEY = "const/vit_positions"
DECODER_START_KEY = "prep/decoder_start"  # (1, chunk, D), see prepare

Weights = Mapping[str, np.ndarray]


# ------------------------------------------------------------------------------ special functions

# Cephes (S. L. Moshier) ndtr.c coefficients, double precision.
_ERF_T = (9.60497373987051638749e0, 9.00260197203842689217e1, 2.23200534594684319226e3,
          7.00332514112805075473e3, 5.55923013010394962768e4)
_ERF_U = (1.0, 3.35617141647503099647e1, 5.21357949780152679795e2, 4.59432382970980127987e3,
          2.26290000613890934246e4, 4.92673942608635921086e4)
_ERFC_P = (2.46196981473530512524e-10, 5.64189564831068821977e-1, 7.46321056442269912687e0,
           4.86371970985681366614e1, 1.96520832956077098242e2, 5.26445194995477358631e2,
           9.34528527171957607540e2, 1.02755188689515710272e3, 5.57535335369399327526e2)
_ERFC_Q = (1.0, 1.32281951154744992508e1, 8.67072140885989742329e1, 3.54937778887819891062e2,
           9.75708501743205489753e2, 1.82390916687909736289e3, 2.24633760818710981792e3,
           1.65666309194161350182e3, 5.57535340817727675546e2)
# Beyond |x| = 8 Cephes switches to a third rational; there erfc < 1.2e-29 and is taken as 0
# (below float32's smallest normal number).
_ERFC_CLAMP = 8.0


def _horner(coefs, x):
    y = np.full_like(x, coefs[0])
    for c in coefs[1:]:
        y *= x
        y += c
    return y


def erfc(x) -> np.ndarray:
    """Complementary error function in float64 (Cephes' erf/erfc rationals, |x| <= 1 and
    1 < |x| < 8, 0 beyond; within 1e-14 relative of math.erfc below |x| = 8 in the tests)."""
    x = np.asarray(x, np.float64)
    ax = np.abs(x)
    z = x * x
    near = 1.0 - x * _horner(_ERF_T, z) / _horner(_ERF_U, z)  # |x| <= 1: 1 - erf(x)
    t = np.clip(ax, 1.0, _ERFC_CLAMP)
    tail = np.exp(-t * t) * _horner(_ERFC_P, t) / _horner(_ERFC_Q, t)  # erfc(|x|), |x| > 1
    tail = np.where(ax < _ERFC_CLAMP, tail, 0.0)
    far = np.where(x < 0, 2.0 - tail, tail)
    return np.where(ax <= 1.0, near, far)


def erf(x) -> np.ndarray:
    return 1.0 - erfc(x)


# Exact GELU for float32 activations. gelu(x) = x Phi(x) = max(x, 0) - |x| Q(|x|) with Q the
# upper normal tail, Q(a) = 0.5 erfc(a / sqrt 2) = exp(-a^2 / 2) R(a), and R smooth and bounded
# (0.5 at 0, ~1 / (a sqrt(2 pi)) beyond). R is one rational of degree 4/5 in a, fitted here
# (Lawson-weighted linearised least squares against mpmath on [0, 12]): relative error 4.0e-9
# on [0, 12], no poles or zeros for a >= 0 (beyond 12, where |x| Q(|x|) < 2.2e-32, it stays
# within 4e-6 relative up to the clamp at 40, past which Q is 0 in float64). Evaluated in
# float64 and rounded once to float32, gelu is within 6.3e-8 relative of the exact value
# (measured; float32's own rounding is 6e-8), in 29 elementwise passes instead of Cephes' two
# erfc branches (~75 passes: the paper preset's ViT spent 30% of its time there).
_GELU_P = (0.5000000019859512, 0.43241345945218396, 0.17890524053144435, 0.03918043328136551,
           0.003902271308551398)
_GELU_Q = (1.0, 1.66271177077269, 1.184459111992159, 0.45804390408931783, 0.0982194700465608,
           0.009781366090339128)
_GELU_CLAMP = 40.0
# Blocks this long keep the float64 temporaries (4 x 128 KiB) in the core's L2 cache.
_GELU_BLOCK = 1 << 14


def _horner_into(coefs, a, out):
    """out = sum_k coefs[k] a^k (float64, in place)."""
    np.multiply(a, coefs[-1], out=out)
    out += coefs[-2]
    for c in coefs[-3::-1]:
        out *= a
        out += c
    return out


def gelu(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Exact GELU as jax.nn.gelu(approximate=False) computes it, 0.5 x erfc(-x / sqrt 2), to
    float32 rounding (see _GELU_P). `out` (x's shape and dtype; may be x) receives it."""
    x = np.asarray(x)
    out = np.empty_like(x) if out is None else out
    if out.shape != x.shape or not out.flags.c_contiguous:
        raise ValueError(f"gelu: out must be a C-contiguous array of x's shape {x.shape}")
    flat, dst = x.reshape(-1), out.reshape(-1)
    n = min(flat.size, _GELU_BLOCK)
    a, e, p, q = (np.empty(n) for _ in range(4))
    for start in range(0, flat.size, _GELU_BLOCK):
        xs, ys = flat[start:start + n], dst[start:start + n]
        k = xs.size
        ak, ek, pk, qk = a[:k], e[:k], p[:k], q[:k]
        np.absolute(xs, out=ak)
        np.minimum(ak, _GELU_CLAMP, out=ak)
        np.multiply(ak, -0.5, out=ek)
        ek *= ak  # -a^2 / 2: exact in float64 for a float32 a
        np.exp(ek, out=ek)
        _horner_into(_GELU_P, ak, pk)
        pk *= ak
        pk *= ek
        pk /= _horner_into(_GELU_Q, ak, qk)  # |x| Q(|x|)
        np.maximum(xs, 0.0, out=ys)
        np.subtract(ys, pk, out=ys, casting="same_kind")  # in float64, rounded once
    return out


# ------------------------------------------------------------------------- load-time layouts

class PreparedWeights(dict):
    """Exported weights plus the layouts `forward` computes with, built once by `prepare`:

      <attn>/qkv/kernel, /bias      a self-attention's query|key|value projections as one
                                    matrix, the query part scaled by 1/sqrt(head_dim), the
                                    value part with a ones column per head (_with_ones_column)
      <dec>/cross_attention/query_scaled/kernel, /bias   the cross-attention query, scaled
      prep/cross_kv/kernel, /bias   every decoder layer's cross-attention key|value (with the
                                    ones columns) projections side by side: the memory is the
                                    same for all of them, so one GEMM serves every layer
      prep/decoder_start            the first decoder layer's self-attention block, a constant
      <vit layer>/attention/out_ls/..., <vit layer>/fc2_ls/...   ViT projections with the
                                    layer scale folded in (diag(lambda) after the Dense)

    Folding a scale into a weight matrix changes results by float32 rounding only (exactly
    nothing where the scale is a power of two, as 1/sqrt(64) is). `counts` caches how many
    layers of each kind the weights hold; `work` hands out the backbone's work arrays.
    """

    counts: dict

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.counts = {}
        self._work = threading.local()

    def work(self, key: str, shape: tuple, fill: float | None = None) -> np.ndarray:
        """The float32 work array `key` of this thread, made (and filled with `fill`) on first
        use and reused by every later query. The convolutions' padded inputs, im2col matrices
        and outputs are 40-220 KB each at the quickstart's sizes, where fresh arrays had
        glibc's malloc hand the memory back after each query and page-fault it in again in the
        next (90 faults, ~0.1 ms of a 1.3 ms query, measured)."""
        store = self._work.__dict__
        a = store.get(key)
        if a is None or a.shape != shape:
            a = store[key] = (np.empty(shape, np.float32) if fill is None
                              else np.full(shape, fill, np.float32))
        return a


def _work(w: Weights, key: str, shape: tuple, fill: float | None = None) -> np.ndarray:
    """PreparedWeights.work, or a fresh array for plain weights (e.g. one layer under test)."""
    if isinstance(w, PreparedWeights):
        return w.work(key, tuple(shape), fill)
    return np.empty(shape, np.float32) if fill is None else np.full(shape, fill, np.float32)


def _scaled(w: Weights, prefix: str, scale) -> tuple[np.ndarray, np.ndarray]:
    return _get(w, f"{prefix}/kernel") * scale, _get(w, f"{prefix}/bias") * scale


def _with_ones_column(w: Weights, prefix: str, heads: int) -> tuple[np.ndarray, np.ndarray]:
    """A value projection (D, heads * hd) widened to (D, heads * (hd + 1)): each head's extra
    column has kernel 0 and bias 1, so it projects to exactly 1 and the product of the softmax
    numerators with the values carries their row sum in that column (`_attend`)."""
    kernel, bias = _get(w, f"{prefix}/kernel"), _get(w, f"{prefix}/bias")
    d_in, hd = kernel.shape[0], kernel.shape[1] // heads
    k = np.zeros((d_in, heads, hd + 1), np.float32)
    k[:, :, :hd] = kernel.reshape(d_in, heads, hd)
    b = np.ones((heads, hd + 1), np.float32)
    b[:, :hd] = bias.reshape(heads, hd)
    return k.reshape(d_in, -1), b.reshape(-1)


def prepare(weights: Weights, cfg: Mapping) -> PreparedWeights:
    """The weights as `forward` reads them fastest (see PreparedWeights): call once at load
    time and pass the result to every `forward` (given raw weights, `forward` prepares them on
    each call)."""
    if isinstance(weights, PreparedWeights):
        return weights
    w = PreparedWeights((k, np.ascontiguousarray(v)) for k, v in weights.items())
    heads = int(cfg["heads"])
    suffix = "/query/kernel"
    prefixes = [k[: -len(suffix)] for k in weights if k.endswith(suffix)]
    for p in prefixes:
        n_heads = VIT_HEADS if p.startswith("backbone/") else heads
        dim = _get(w, f"{p}/query/kernel").shape[-1]
        scale = np.float32(1.0 / math.sqrt(dim // n_heads))
        if p.endswith("cross_attention"):
            w[f"{p}/query_scaled/kernel"], w[f"{p}/query_scaled/bias"] = _scaled(
                w, f"{p}/query", scale)
            continue
        q_kernel, q_bias = _scaled(w, f"{p}/query", scale)
        v_kernel, v_bias = _with_ones_column(w, f"{p}/value", n_heads)
        w[f"{p}/qkv/kernel"] = np.concatenate([q_kernel, _get(w, f"{p}/key/kernel"), v_kernel],
                                              axis=1)
        w[f"{p}/qkv/bias"] = np.concatenate([q_bias, _get(w, f"{p}/key/bias"), v_bias])
    kernels, biases = [], []
    for i in range(int(cfg["dec_layers"])):
        p = f"dec_layer_{i}/cross_attention"
        v_kernel, v_bias = _with_ones_column(w, f"{p}/value", heads)
        kernels += [_get(w, f"{p}/key/kernel"), v_kernel]
        biases += [_get(w, f"{p}/key/bias"), v_bias]
    w["prep/cross_kv/kernel"] = np.concatenate(kernels, axis=1)
    w["prep/cross_kv/bias"] = np.concatenate(biases)
    for i in range(_count(w, "backbone/layer_{}")):
        p = f"backbone/layer_{i}"
        for dense_name, scale_name in (("attention/out", "layer_scale1"), ("fc2", "layer_scale2")):
            lam = _get(w, f"{p}/{scale_name}/lambda1")
            w[f"{p}/{dense_name}_ls/kernel"], w[f"{p}/{dense_name}_ls/bias"] = _scaled(
                w, f"{p}/{dense_name}", lam)
    # The decoder's input is its query embedding, whatever the observation: the first layer's
    # self-attention block is a constant, computed here by the same function.
    queries = _get(w, "queries/embedding")[None, : int(cfg["chunk"])].copy()
    w[DECODER_START_KEY] = decoder_self_block(w, "dec_layer_0", queries, heads)
    return w


# ---------------------------------------------------------------------------------------- layers

def _get(w: Weights, key: str) -> np.ndarray:
    try:
        return w[key]
    except KeyError:
        raise KeyError(f"policy weights: missing {key!r} (the forward pass needs it)") from None


def dense(w: Weights, prefix: str, x: np.ndarray, bias: bool = True) -> np.ndarray:
    kernel = _get(w, f"{prefix}/kernel")
    # One GEMM over every leading axis (np.matmul would loop over a 3-D batch).
    y = (x.reshape(-1, x.shape[-1]) @ kernel).reshape(*x.shape[:-1], kernel.shape[-1])
    if bias:
        y += _get(w, f"{prefix}/bias")
    return y


def relu(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    return np.maximum(x, 0.0, out=out)


def _normalize(x, mean, var, scale, bias, eps):
    """Flax's _normalize: (x - mean) * (rsqrt(var + eps) * scale) + bias, in float32."""
    var += np.float32(eps)
    np.sqrt(var, out=var)
    np.divide(np.float32(1.0), var, out=var)
    y = x - mean
    y *= var * scale
    y += bias
    return y


@functools.lru_cache(maxsize=None)
def _ones(n: int) -> np.ndarray:
    v = np.ones(n, np.float32)
    v.flags.writeable = False
    return v


@functools.lru_cache(maxsize=None)
def _membership(channels: int, groups: int) -> np.ndarray:
    """(channels, groups) 0/1: which group each channel belongs to (contiguous blocks)."""
    m = np.repeat(np.eye(groups, dtype=np.float32), channels // groups, axis=0)
    m.flags.writeable = False
    return m


@functools.lru_cache(maxsize=None)
def _mean_vector(n: int) -> np.ndarray:
    v = np.full(n, 1.0 / n, np.float32)
    v.flags.writeable = False
    return v


def layer_norm(w: Weights, prefix: str, x: np.ndarray, eps: float = NORM_EPS) -> np.ndarray:
    d = x.shape[-1]
    x2 = x.reshape(-1, d)
    stats_shape = (*x.shape[:-1], 1)
    # row means as GEMVs with a (1/d, ..., 1/d) vector: numpy's own reduction over many short
    # rows costs several times more (its per-row setup); float32 accumulation either way, and
    # 1/d is exact for the power-of-two widths (64, 256, 512)
    inv = _mean_vector(d)
    mean = (x2 @ inv).reshape(stats_shape)
    var = ((x2 * x2) @ inv).reshape(stats_shape)
    var -= mean * mean
    np.maximum(var, 0.0, out=var)
    return _normalize(x, mean, var, _get(w, f"{prefix}/scale"), _get(w, f"{prefix}/bias"), eps)


def group_norm(w: Weights, prefix: str, x: np.ndarray, groups: int,
               eps: float = NORM_EPS) -> np.ndarray:
    """x (N, H, W, C): statistics per sample and group of C // groups channels."""
    n, h, wd, c = x.shape
    cg = c // groups
    flat = x.reshape(n, h * wd, c)
    # per-channel sums over the spatial positions (a GEMV per sample), then per group (a 0/1
    # matrix): one pass over x per moment
    ones, member = _ones(h * wd), _membership(c, groups)
    count = np.float32(h * wd * cg)
    mean = (ones @ flat) @ member
    mean /= count
    square = _work(w, f"{prefix}/square", flat.shape)
    var = (ones @ np.multiply(flat, flat, out=square)) @ member
    var /= count
    var -= mean * mean
    np.maximum(var, 0.0, out=var)
    # per (sample, channel): every channel of a group shares its group's statistics
    mean_c = np.repeat(mean, cg, axis=1)[:, None, :]
    var_c = np.repeat(var, cg, axis=1)[:, None, :]
    y = _normalize(flat, mean_c, var_c, _get(w, f"{prefix}/scale"), _get(w, f"{prefix}/bias"),
                   eps)
    return y.reshape(x.shape)


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """lax's "SAME" padding of one spatial axis: (low, high), the odd pixel at the end."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _windows(x: np.ndarray, kh: int, kw: int, stride: int) -> np.ndarray:
    """(N, H, W, C) already padded -> (N, oh, ow, kh, kw, C) strided view (no copy; the
    ndarray constructor costs a tenth of sliding_window_view's Python)."""
    x = np.ascontiguousarray(x)
    n, h, wd, c = x.shape
    sn, sh, sw, sc = x.strides
    shape = (n, (h - kh) // stride + 1, (wd - kw) // stride + 1, kh, kw, c)
    return np.ndarray(shape, x.dtype, buffer=x, strides=(sn, sh * stride, sw * stride, sh, sw, sc))


def _pad_spatial(w: Weights, key: str, x: np.ndarray, padding, kh: int, kw: int, stride: int,
                 value: float = 0.0) -> np.ndarray:
    """x (N, H, W, C) padded as lax pads it, in the work array `key`: its border is filled
    once, when it is made, and each call copies only the interior (np.pad costs ~20 us of
    Python per call)."""
    if padding == "VALID":
        return x
    if padding == "SAME":
        ph, pw = same_padding(x.shape[1], kh, stride), same_padding(x.shape[2], kw, stride)
    else:
        ph = pw = (int(padding), int(padding))
    if ph == pw == (0, 0):
        return x
    n, h, wd, c = x.shape
    out = _work(w, key, (n, h + sum(ph), wd + sum(pw), c), fill=value)
    out[:, ph[0]:ph[0] + h, pw[0]:pw[0] + wd] = x
    return out


def conv2d(w: Weights, prefix: str, x: np.ndarray, stride: int = 1, padding="SAME",
           bias: bool = True) -> np.ndarray:
    """nn.Conv on NHWC with an HWIO kernel: im2col, then one GEMM. With PreparedWeights the
    result is the layer's work array (`_work`), valid until this layer runs again."""
    kernel = _get(w, f"{prefix}/kernel")
    kh, kw, cin, cout = kernel.shape
    x = _pad_spatial(w, f"{prefix}/padded", x, padding, kh, kw, stride)
    if kh == kw == 1:
        windows = x[:, ::stride, ::stride, None, None, :]
    elif kh == kw == stride and padding == "VALID" and x.shape[1] % kh == 0 == x.shape[2] % kw:
        # non-overlapping patches (the ViT's patch embedding): a reshape, no window view
        n, h, wd, _ = x.shape
        windows = x.reshape(n, h // kh, kh, wd // kw, kw, cin).transpose(0, 1, 3, 2, 4, 5)
    else:
        windows = _windows(x, kh, kw, stride)
    n, oh, ow = windows.shape[:3]
    cols = _work(w, f"{prefix}/cols", (n * oh * ow, kh * kw * cin))
    np.copyto(cols.reshape(windows.shape), windows)
    y = _work(w, f"{prefix}/out", (n * oh * ow, cout))
    np.matmul(cols, kernel.reshape(kh * kw * cin, cout), out=y)
    if bias:
        y += _get(w, f"{prefix}/bias")
    return y.reshape(n, oh, ow, cout)


def max_pool_same(x: np.ndarray, window: int, stride: int, w: Weights | None = None,
                  key: str = "max_pool") -> np.ndarray:
    x = _pad_spatial(w, f"{key}/padded", x, "SAME", window, window, stride, value=-np.inf)
    return _windows(x, window, window, stride).max(axis=(3, 4))


# Logits per block of the attention loop (4 MiB of float32), which bounds the temporaries at
# any batch or token count. Measured on the paper preset (8 x 770 x 770 logits per encoder
# layer): blocks of 2^18 to 2^22 elements or none all ran within 5% of one another, smaller
# blocks slower (more, thinner GEMMs).
_LOGITS_BLOCK = 1 << 20


def _attend(q: np.ndarray, k: np.ndarray, v: np.ndarray) -> np.ndarray:
    """softmax(q k^T) v for queries (B, T, N, hd) already scaled by 1/sqrt(hd), keys (B, S, N,
    hd) and values with a ones column (B, S, N, hd + 1) (`_with_ones_column`; strided views
    are fine) -> (B, T, N, hd), float32.

    The softmax subtracts each row's maximum and is normalised after the product with the
    values: (e v) / sum e instead of (e / sum e) v, the same up to float32 rounding, on hd
    instead of S columns, and sum e comes out of the same GEMM as e v (the ones column) instead
    of a reduction over short rows, which numpy makes slow."""
    b, t, n, hd = q.shape
    s = k.shape[1]
    out = np.empty((b, t, n, hd), np.float32)
    rows = max(1, _LOGITS_BLOCK // (n * s))
    for i in range(b):
        qh, kh = q[i].transpose(1, 0, 2), k[i].transpose(1, 2, 0)  # (N, T, hd), (N, hd, S)
        vh, oh = v[i].transpose(1, 0, 2), out[i].transpose(1, 0, 2)
        for r in range(0, t, rows):
            e = qh[:, r:r + rows] @ kh  # (N, rows, S) logits
            e -= np.maximum.reduce(e, axis=-1, keepdims=True)
            np.exp(e, out=e)
            ev = e @ vh  # (N, rows, hd + 1): numerators, row sums
            np.divide(ev[..., :hd], ev[..., hd:], out=oh[:, r:r + rows])
    return out


def _split_heads(y: np.ndarray, heads: int) -> np.ndarray:
    """(..., heads * h) -> (..., heads, h), a view where numpy can make one."""
    return y.reshape(*y.shape[:-1], heads, y.shape[-1] // heads)


def self_attention(w: PreparedWeights, prefix: str, x: np.ndarray, heads: int,
                   out_proj: str = "out") -> np.ndarray:
    """layers.Attention without a mask (inference never masks), kv = x: (B, T, D) -> (B, T, D).
    `out_proj` names the output Dense under `prefix` (the ViT's has its layer scale folded)."""
    d = x.shape[-1]
    qkv = dense(w, f"{prefix}/qkv", x)  # (B, T, D | D | heads * (hd + 1))
    out = _attend(_split_heads(qkv[..., :d], heads), _split_heads(qkv[..., d:2 * d], heads),
                  _split_heads(qkv[..., 2 * d:], heads))
    return dense(w, f"{prefix}/{out_proj}", out.reshape(x.shape))


def cross_attention(w: PreparedWeights, prefix: str, x: np.ndarray, heads: int,
                    k: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Attention of x (B, T, D) over the memory's keys (B, S, heads, hd) and values with a ones
    column (B, S, heads, hd + 1)."""
    q = _split_heads(dense(w, f"{prefix}/query_scaled", x), heads)
    return dense(w, f"{prefix}/out", _attend(q, k, v).reshape(x.shape))


def encoder_layer(w: PreparedWeights, prefix: str, x: np.ndarray, heads: int) -> np.ndarray:
    """Pre-norm encoder layer, updating x (B, T, D) in place (the caller owns it)."""
    x += self_attention(w, f"{prefix}/attention", layer_norm(w, f"{prefix}/norm1", x), heads)
    h = dense(w, f"{prefix}/mlp/fc1", layer_norm(w, f"{prefix}/norm2", x))
    x += dense(w, f"{prefix}/mlp/fc2", relu(h, out=h))
    return x


def decoder_self_block(w: PreparedWeights, prefix: str, x: np.ndarray, heads: int) -> np.ndarray:
    """A pre-norm decoder layer's self-attention block, x (B, chunk, D) updated in place."""
    x += self_attention(w, f"{prefix}/self_attention", layer_norm(w, f"{prefix}/norm1", x), heads)
    return x


def decoder_memory_block(w: PreparedWeights, prefix: str, x: np.ndarray, k: np.ndarray,
                         v: np.ndarray, heads: int) -> np.ndarray:
    """The rest of the decoder layer: cross-attention over the memory's keys/values of this
    layer (B, S, heads, hd) and the MLP, x updated in place."""
    x += cross_attention(w, f"{prefix}/cross_attention", layer_norm(w, f"{prefix}/norm2", x),
                         heads, k, v)
    h = dense(w, f"{prefix}/mlp/fc1", layer_norm(w, f"{prefix}/norm3", x))
    x += dense(w, f"{prefix}/mlp/fc2", relu(h, out=h))
    return x


# ------------------------------------------------------------------------------------- backbones

def _count(w: Weights, pattern: str) -> int:
    """How many consecutive `pattern.format(i)` prefixes the weights hold."""
    counts = getattr(w, "counts", None)
    if counts is not None and pattern in counts:
        return counts[pattern]
    n = 0
    while any(k.startswith(pattern.format(n) + "/") for k in w):
        n += 1
    if counts is not None:
        counts[pattern] = n
    return n


def small_cnn(w: Weights, x: np.ndarray, prefix: str = "backbone") -> np.ndarray:
    n_convs = _count(w, f"{prefix}/conv{{}}")
    if n_convs == 0:
        raise KeyError(f"policy weights: no {prefix}/conv0 (a small_cnn backbone)")
    for i in range(n_convs):
        x = conv2d(w, f"{prefix}/conv{i}", x, stride=2)
        groups = min(SMALL_CNN_MAX_GROUPS, x.shape[-1])
        x = group_norm(w, f"{prefix}/norm{i}", x, groups)
        relu(x, out=x)
    return x


def _basic_block(w: Weights, prefix: str, x: np.ndarray, stride: int) -> np.ndarray:
    h = conv2d(w, f"{prefix}/conv1", x, stride, bias=False)
    h = group_norm(w, f"{prefix}/norm1", h, RESNET_GROUPS)
    h = conv2d(w, f"{prefix}/conv2", relu(h, out=h), 1, bias=False)
    h = group_norm(w, f"{prefix}/norm2", h, RESNET_GROUPS)
    if f"{prefix}/down/kernel" in w:
        x = conv2d(w, f"{prefix}/down", x, stride, bias=False)
        x = group_norm(w, f"{prefix}/down_norm", x, RESNET_GROUPS)
    h += x
    return relu(h, out=h)


def resnet18(w: Weights, x: np.ndarray, prefix: str = "backbone",
             max_pool: bool = True) -> np.ndarray:
    """`max_pool=False` is `resnet18_s16` (output stride 16): the same weights."""
    x = conv2d(w, f"{prefix}/stem", x, stride=2, padding=3, bias=False)
    x = group_norm(w, f"{prefix}/stem_norm", x, RESNET_GROUPS)
    relu(x, out=x)
    if max_pool:
        x = max_pool_same(x, 3, 2, w, f"{prefix}/max_pool")
    for stage in range(len(RESNET_STAGES)):
        for block in range(2):
            stride = 2 if stage > 0 and block == 0 else 1
            x = _basic_block(w, f"{prefix}/layer{stage + 1}_{block}", x, stride)
    return x


def dinov2(w: PreparedWeights, x: np.ndarray, prefix: str = "backbone",
           positions: np.ndarray | None = None) -> np.ndarray:
    """ViT-S/14 patch tokens after the final norm: (N, H, W, 3) -> (N, H/14, W/14, dim).

    `positions` (1, 1 + gh*gw, dim) is the position table already interpolated to this grid
    (`const/vit_positions` in exported weights); the pretrained table is used as is when the
    grid is the pretrained one.
    """
    n, h, wd, _ = x.shape
    if h % VIT_PATCH or wd % VIT_PATCH:
        raise ValueError(f"ViT-S/14 needs image sides divisible by {VIT_PATCH}, got {h}x{wd}")
    emb = f"{prefix}/embeddings"
    t = conv2d(w, f"{emb}/projection", x, stride=VIT_PATCH, padding="VALID")
    _, gh, gw, d = t.shape
    t = t.reshape(n, gh * gw, d)
    cls = np.broadcast_to(_get(w, f"{emb}/cls_token"), (n, 1, d))
    t = np.concatenate([cls, t], axis=1)
    if positions is None:
        positions = _get(w, f"{emb}/position_embeddings")
    if positions.shape != (1, 1 + gh * gw, d):
        raise ValueError(
            f"ViT position table has shape {positions.shape}, expected {(1, 1 + gh * gw, d)} for "
            f"a {gh}x{gw} patch grid (export the policy at this image size)")
    t += positions
    for i in range(_count(w, f"{prefix}/layer_{{}}")):
        p = f"{prefix}/layer_{i}"
        # the layer scales are folded into attention/out_ls and fc2_ls (prepare)
        t += self_attention(w, f"{p}/attention", layer_norm(w, f"{p}/norm1", t), VIT_HEADS,
                            out_proj="out_ls")
        hdn = dense(w, f"{p}/fc1", layer_norm(w, f"{p}/norm2", t))
        t += dense(w, f"{p}/fc2_ls", gelu(hdn, out=hdn))
    t = layer_norm(w, f"{prefix}/layernorm", t)
    return t[:, 1:].reshape(n, gh, gw, d)


def backbone_features(w: Weights, backbone: str, images_uint8: np.ndarray) -> np.ndarray:
    """(B, n_cam, H, W, 3) uint8 -> (B, n_cam, h, w, C) float32: every camera of every sample
    in one batched pass. `w` as `prepare` returns it (the ViT reads its fused layouts)."""
    b, n = images_uint8.shape[:2]
    x = transforms.imagenet_normalize(images_uint8.reshape(b * n, *images_uint8.shape[2:]), np)
    forward = BACKBONE_FORWARD.get(backbone)
    if forward is None:
        raise ValueError(f"unknown backbone {backbone!r}: expected one of "
                         f"{list(BACKBONE_FORWARD)}")
    f = forward(w, x)
    return f.reshape(b, n, *f.shape[1:])


# Every backbone of jaxact.models.BACKBONES, written in numpy (a test keeps the two lists equal;
# this module cannot import the Flax one).
BACKBONE_FORWARD: dict[str, Callable[[Weights, np.ndarray], np.ndarray]] = {
    "small_cnn": small_cnn,
    "resnet18": functools.partial(resnet18, max_pool=True),
    "resnet18_s16": functools.partial(resnet18, max_pool=False),
    "vit_s14": lambda w, x: dinov2(w, x, positions=w.get(VIT_POSITIONS_KEY)),
}


# ---------------------------------------------------------------------------------------- ACT

def forward(weights: Weights, cfg: Mapping, state: np.ndarray, ft: np.ndarray,
            images_uint8: np.ndarray) -> np.ndarray:
    """ACT inference (z = 0): normalized state (B, state_dim), F/T (B, ft_dim), images
    (B, n_cam, H, W, 3) uint8 -> normalized action chunk (B, chunk, action_dim) float32.

    `cfg` is the ACTConfig as a dict (hidden, heads, enc_layers, dec_layers, chunk, state_dim,
    ft_dim, action_dim, n_cameras, backbone). `weights` are the exported weights, best
    `prepare(weights, cfg)`-ed once (raw ones are prepared on every call).
    """
    w = prepare(weights, cfg)
    hidden, heads = int(cfg["hidden"]), int(cfg["heads"])
    state = np.asarray(state, np.float32)
    ft = np.asarray(ft, np.float32)
    images_uint8 = np.asarray(images_uint8)
    if images_uint8.dtype != np.uint8:
        raise TypeError(f"images must be uint8, got {images_uint8.dtype}")
    if images_uint8.ndim != 5 or images_uint8.shape[1] != cfg["n_cameras"]:
        raise ValueError(f"images must be (B, {cfg['n_cameras']}, H, W, 3), got "
                         f"{images_uint8.shape}")
    proprio = np.concatenate([state, ft], axis=-1)
    if proprio.shape[-1] != cfg["state_dim"] + cfg["ft_dim"]:
        raise ValueError(f"state ++ ft must be {cfg['state_dim'] + cfg['ft_dim']}-D, got "
                         f"{proprio.shape[-1]}")
    b = proprio.shape[0]

    feats = backbone_features(w, cfg["backbone"], images_uint8)
    _, n, fh, fw, _ = feats.shape
    tokens = dense(w, "feature_proj", feats)
    pos = _get(w, IMAGE_POSITIONS_KEY)
    if pos.shape != (fh, fw, hidden):
        raise ValueError(f"{IMAGE_POSITIONS_KEY} has shape {pos.shape}, expected "
                         f"{(fh, fw, hidden)} for {fh}x{fw} feature maps")
    cam = _get(w, "camera_embed/embedding")[:n, None, None, :]
    tokens += pos[None] + cam

    # z = 0: the latent token is latent_proj's bias (0 @ kernel adds exactly nothing).
    latent = np.broadcast_to(_get(w, "latent_proj/bias"), (b, hidden))
    head = np.stack([latent, dense(w, "proprio_proj", proprio)], axis=1)
    head += _get(w, "token_type/embedding")[None, :2]
    memory = np.concatenate([head, tokens.reshape(b, n * fh * fw, hidden)], axis=1)
    for i in range(int(cfg["enc_layers"])):
        memory = encoder_layer(w, f"enc_layer_{i}", memory, heads)
    memory = layer_norm(w, "enc_norm", memory)

    # every decoder layer's cross-attention keys and values in one GEMM over the memory
    layers = int(cfg["dec_layers"])
    kv = dense(w, "prep/cross_kv", memory).reshape(b, memory.shape[1], layers, -1)
    keys = _split_heads(kv[..., :hidden], heads)  # (B, S, layers, heads, hd)
    values = _split_heads(kv[..., hidden:], heads)  # (B, S, layers, heads, hd + 1)
    x = np.repeat(_get(w, DECODER_START_KEY), b, axis=0)  # owned: updated in place
    for i in range(layers):
        if i > 0:  # the first layer's self-attention block is DECODER_START_KEY (prepare)
            x = decoder_self_block(w, f"dec_layer_{i}", x, heads)
        x = decoder_memory_block(w, f"dec_layer_{i}", x, keys[:, :, i], values[:, :, i], heads)
    return dense(w, "action_head", layer_norm(w, "dec_norm", x)).astype(np.float32)


# ------------------------------------------------------------------------------- export format

FORMAT_NAME = "jaxact-policy"
# 2: an npz may store its weights as bfloat16 bit patterns (metadata "weights_dtype":
# "bfloat16"; those arrays are uint16), half the size. Float32 exports are still written as
# version 1, so a reader from before bfloat16 storage loads them.
FORMAT_VERSION = 2
FLOAT32_FORMAT_VERSION = 1
WEIGHT_DTYPES = ("float32", "bfloat16")
META_KEY = "__meta__"  # npz entry: the metadata JSON (a 0-d unicode array)
HASH_KEY = "__sha256__"  # npz entry: content_hash(weights, metadata)
ONNX_META_KEY = "jaxact_meta"  # ONNX metadata_props
ONNX_HASH_KEY = "jaxact_sha256"
# The ONNX file's hash is sha256(file bytes with the hash value replaced by this placeholder of
# the same length), so a reader needs no protobuf library to check it.
ONNX_HASH_PLACEHOLDER = "jaxact-sha256-placeholder".ljust(64, "#")


def content_hash(weights: Mapping[str, np.ndarray], meta_text: str) -> str:
    """sha256 over the metadata text and every weight's name, dtype, shape and bytes."""
    h = hashlib.sha256()
    h.update(FORMAT_NAME.encode() + b"\0" + meta_text.encode("utf-8") + b"\0")
    for name in sorted(weights):
        a = np.ascontiguousarray(weights[name])
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def bfloat16_bits_to_float32(bits: np.ndarray) -> np.ndarray:
    """uint16 bfloat16 bit patterns -> the float32 values they encode (exact: a bfloat16 is the
    top half of a float32)."""
    return (np.asarray(bits, np.uint16).astype(np.uint32) << 16).view(np.float32)


def _decode_weights(weights: dict, meta: Mapping[str, Any], where: str) -> dict:
    """The float32 weights the forward reads, from an npz's stored arrays (`weights_dtype`:
    float32, or bfloat16 where the network's arrays are uint16 bit patterns and the
    precomputed tables stay float32)."""
    dtype = meta.get("weights_dtype", "float32")
    if dtype not in WEIGHT_DTYPES:
        raise ValueError(f"{where}: weights_dtype {dtype!r} is not one jaxact writes "
                         f"(expected one of {list(WEIGHT_DTYPES)})")
    allowed = (np.float32,) if dtype == "float32" else (np.float32, np.uint16)
    bad = sorted(k for k, v in weights.items() if v.dtype.type not in allowed)
    if bad:
        raise ValueError(f"{where}: weights {bad[:3]} are {weights[bad[0]].dtype}, expected "
                         f"{' or '.join(np.dtype(t).name for t in allowed)} for {dtype} storage")
    return {k: bfloat16_bits_to_float32(v) if v.dtype == np.uint16 else v
            for k, v in weights.items()}


def onnx_content_hash(model_bytes: bytes, digest: str) -> str:
    """The hash of an ONNX export whose metadata holds `digest` (see ONNX_HASH_PLACEHOLDER)."""
    if model_bytes.count(digest.encode()) != 1:
        return ""  # the stored hash must occur exactly once; anything else is not our file
    return hashlib.sha256(model_bytes.replace(digest.encode(),
                                              ONNX_HASH_PLACEHOLDER.encode())).hexdigest()


def check_meta(meta: Any, where: str) -> dict:
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{where}: not a jaxact policy export (metadata 'format' is not "
                         f"{FORMAT_NAME!r})")
    version = meta.get("format_version")
    if not isinstance(version, int):
        raise ValueError(f"{where}: not a jaxact policy export (no integer format_version)")
    if version > FORMAT_VERSION:
        raise ValueError(f"{where}: export format version {version} is newer than this jaxact "
                         f"reads ({FORMAT_VERSION}): upgrade jaxact on this computer")
    if version < 1:
        raise ValueError(f"{where}: export format version {version} is not one jaxact wrote")
    for key in ("act_config", "chain", "input_image_shape", "envelope", "exec", "backend"):
        if key not in meta:
            raise ValueError(f"{where}: export metadata lacks {key!r}")
    # Exports written before they recorded their checkpoint's schema come from schema <= 2.
    schema = meta.get("checkpoint_schema", 2)
    if not isinstance(schema, int) or isinstance(schema, bool):
        raise ValueError(f"{where}: export metadata 'checkpoint_schema' must be an integer, got "
                         f"{schema!r}")
    chain = meta["chain"]
    if not isinstance(chain, dict):
        raise ValueError(f"{where}: export metadata 'chain' must be an object (the chain's "
                         f"to_meta()), got {type(chain).__name__}")
    if isinstance(chain.get("encoding"), str):
        encodings.check_meaning(chain["encoding"], schema, where)
    return meta


def _parse_meta(text: str, where: str) -> dict:
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not a jaxact policy export (metadata is not JSON: {e})") from None
    return check_meta(meta, where)


def read_npz(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """(weights, metadata) of an npz export, its content hash checked; never unpickles."""
    where = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            files = list(z.files)
            if META_KEY not in files or HASH_KEY not in files:
                raise ValueError(f"{where}: not a jaxact policy export (no {META_KEY}/{HASH_KEY} "
                                 f"entries; has {files[:5]}{'...' if len(files) > 5 else ''})")
            meta_text = str(z[META_KEY][()])
            digest = str(z[HASH_KEY][()])
            weights = {k: z[k] for k in files if k not in (META_KEY, HASH_KEY)}
    except FileNotFoundError:
        raise ValueError(f"{where}: no such file") from None
    except ValueError as e:
        if str(e).startswith(where):
            raise
        raise ValueError(f"{where}: not a readable jaxact policy export ({e})") from None
    except (zipfile.BadZipFile, OSError, EOFError, KeyError) as e:
        raise ValueError(f"{where}: not a readable jaxact policy export (truncated or damaged "
                         f"npz: {type(e).__name__}: {e})") from None
    meta = _parse_meta(meta_text, where)
    if content_hash(weights, meta_text) != digest:
        raise ValueError(f"{where}: content hash mismatch: the file was modified or damaged "
                         "after export (re-export it)")
    return _decode_weights(weights, meta, where), meta


def _float32_stats(stats: Mapping[str, normalize.Stats]) -> dict[str, normalize.Stats]:
    """Statistics as float32 arrays, as the JAX policy holds them (so both normalize alike)."""
    fields = ("mean", "std", "min", "max", "q01", "q99")
    return {k: dataclasses.replace(v, **{f: np.asarray(getattr(v, f), np.float32) for f in fields})
            for k, v in stats.items()}


def chain_from_meta(meta: Mapping[str, Any], where: str = "policy export") -> transforms.Chain:
    c = transforms.Chain.from_meta(meta["chain"], where=where)
    return dataclasses.replace(c, stats=_float32_stats(c.stats))


def _inconsistent(source: str, e: Exception) -> ValueError:
    return ValueError(f"{source}: the network does not run on its weights and act_config (an "
                      f"inconsistent export? re-export it): {type(e).__name__}: "
                      f"{(str(e).splitlines() or [''])[0][:200]}")


class NumpyPolicy:
    """A jaxact policy export, acting with numpy (npz) or onnxruntime (onnx).

    `network(inputs)` maps one world's model inputs {"state" (D,), "ft" (6,), "images" (n_cam,
    h, w, 3) uint8 at the model size} to the normalized chunk (H, D); everything else is the
    shared chain (`jaxact.transforms`) and execution code (`jaxact.execution`) with xp=numpy.
    """

    def __init__(self, meta: Mapping[str, Any], network: Callable[[dict], np.ndarray],
                 source: str = "policy export"):
        self.meta = check_meta(dict(meta), source)
        self.source = source
        self.network = network
        self.act_config = dict(meta["act_config"])
        self.chain = chain_from_meta(meta, source)
        self.spec: RobotSpec = self.chain.spec
        self.envelope = execution.Envelope.from_dict(meta["envelope"], where=f"{source}: envelope")
        self.chunk = int(self.act_config["chunk"])
        self.mode = execution.ExecMode.parse(meta["exec"]["exec"], self.chunk,
                                             m=float(meta["exec"].get("m",
                                                                      execution.DEFAULT_ENSEMBLE_M)))
        self.input_image_shape = tuple(int(v) for v in meta["input_image_shape"])
        self._envelope_arrays = self.envelope.arrays()
        self._carry: dict | None = None

    # ---- loading ------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> "NumpyPolicy":
        """An export written by `python -m jaxact.export` (.npz, or .onnx with onnxruntime)."""
        path = Path(path)
        if first_bytes(path, "a policy export") == ZIP_MAGIC:  # the npz format
            weights, meta = read_npz(path)
            return cls.from_weights(weights, meta, str(path))
        if path.suffix == ".onnx":
            return cls.from_onnx(path.read_bytes(), str(path))
        raise ValueError(f"{path}: not a jaxact policy export (neither an npz archive nor a "
                         ".onnx file)")

    @classmethod
    def from_weights(cls, weights: Mapping[str, np.ndarray], meta: Mapping[str, Any],
                     source: str = "policy export") -> "NumpyPolicy":
        """The numpy forward pass over `weights` (export.inference_weights)."""
        cfg = dict(meta["act_config"])
        try:
            weights = prepare(weights, cfg)  # the load-time layouts, once
        except Exception as e:  # noqa: BLE001 — a missing weight, a config that does not fit
            raise _inconsistent(source, e) from None

        def network(inputs):
            return forward(weights, cfg, inputs["state"][None], inputs["ft"][None],
                           inputs["images"][None])[0]

        return cls(meta, network, source)

    @classmethod
    def from_onnx(cls, model_bytes: bytes, source: str = "policy.onnx") -> "NumpyPolicy":
        """The network run by onnxruntime (imported here: only ONNX users need it)."""
        try:
            import onnxruntime as ort
        except ImportError:
            raise ImportError(f"{source}: running an ONNX export needs onnxruntime "
                              "(pip install onnxruntime), or export with --format npz") from None
        options = ort.SessionOptions()
        options.log_severity_level = 3  # no warnings about initializers it folded away
        try:
            session = ort.InferenceSession(model_bytes, options,
                                           providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise ValueError(f"{source}: not a readable ONNX model ({type(e).__name__}: "
                             f"{str(e).splitlines()[0][:200]})") from None
        props = session.get_modelmeta().custom_metadata_map
        if ONNX_META_KEY not in props or ONNX_HASH_KEY not in props:
            raise ValueError(f"{source}: not a jaxact policy export (the ONNX model has no "
                             f"{ONNX_META_KEY}/{ONNX_HASH_KEY} metadata)")
        meta = _parse_meta(props[ONNX_META_KEY], source)
        digest = props[ONNX_HASH_KEY]
        if onnx_content_hash(model_bytes, digest) != digest:
            raise ValueError(f"{source}: content hash mismatch: the file was modified or damaged "
                             "after export (re-export it)")
        names = [i.name for i in session.get_inputs()]

        def network(inputs):
            feed = {"state": inputs["state"][None].astype(np.float32),
                    "ft": inputs["ft"][None].astype(np.float32),
                    "images": inputs["images"][None]}
            return session.run(None, {k: feed[k] for k in names})[0][0]

        return cls(meta, network, source)

    # ---- properties ---------------------------------------------------------------------------
    @property
    def cameras(self) -> tuple[str, ...]:
        return self.spec.cameras

    @property
    def fps(self) -> float:
        return self.spec.fps

    @property
    def clamp_counts(self) -> np.ndarray:
        """How often the envelope clamped each joint in this episode."""
        if self._carry is None:
            return np.zeros(self.spec.action_dim, np.int64)
        return np.asarray(self._carry["clamps"], np.int64)

    # ---- acting -------------------------------------------------------------------------------
    def reset(self) -> None:
        """The next act() is the first step of a new episode."""
        self._carry = None

    def check_obs(self, obs: Mapping[str, Any]) -> dict:
        """The observation as float32 / uint8 arrays (cameras stacked in the policy's order),
        or a clear error for what is wrong (`jaxact.transforms.check_observation`)."""
        out = transforms.check_observation(obs, self.spec, self.cameras, self.input_image_shape)
        out["images"] = np.stack([out["images"][c] for c in self.cameras])
        return out

    def model_inputs(self, carry: Mapping[str, Any], obs: Mapping[str, Any]) -> dict:
        """The network's inputs for one checked observation (the chain, xp=numpy)."""
        return {"state": self.chain.model_state(obs["state"], carry["s0"], np),
                "ft": self.chain.model_ft(obs["ft"], carry["ft0"], np),
                "images": self.chain.model_images(obs["images"], np)}

    def query(self, carry: dict, obs: Mapping[str, Any]) -> dict:
        """Run the network on a checked observation, absorb its decoded chunk."""
        inputs = self.model_inputs(carry, obs)
        try:
            pred = np.asarray(self.network(inputs), np.float32)
        except Exception as e:  # noqa: BLE001 — numpy's or onnxruntime's own error types
            raise _inconsistent(self.source, e) from None
        want = (self.chunk, self.spec.action_dim)
        if pred.shape != want:
            raise ValueError(f"{self.source}: the network returned a {pred.shape} chunk, expected "
                             f"{want} (an inconsistent export? re-export it)")
        chunk = self.chain.decode_actions(pred, obs["state"], carry["s0"], np)
        return execution.absorb(carry, chunk, self.mode, np)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The (D,) absolute joint targets for this observation of the current episode."""
        obs = self.check_obs(obs)
        if self._carry is None:
            self._carry = execution.init_carry(obs["state"], obs["ft"], self.chunk, np)
        if bool(execution.needs_query(self._carry, self.mode, np)):
            self._carry = self.query(self._carry, obs)
        self._carry, target = execution.emit(self._carry, obs["state"], self._envelope_arrays,
                                             self.mode, np)
        return np.asarray(target, np.float32)
