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
    no erf, so `erfc` below is Cephes' rational approximation evaluated in float64 (|error| <
    1e-15 against math.erfc; the tests check it).
  - Softmax in float32 with the row maximum subtracted; logits scaled by 1/sqrt(head_dim) after
    the q.k product, as jax.nn.dot_product_attention does.
  - Images: the chain's ImageNet scaling (`transforms.imagenet_normalize`, xp=numpy).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from jaxact import encodings, execution, normalize, transforms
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


# GELU runs over blocks this long: erfc is ~60 elementwise passes, which stay in the cache for
# a block (2x faster than whole-array passes over ViT-S's 3 x 257 x 1536 activations here).
_GELU_BLOCK = 1 << 15


def gelu(x: np.ndarray) -> np.ndarray:
    """Exact GELU as jax.nn.gelu(approximate=False): 0.5 x erfc(-x / sqrt 2), evaluated in
    float64 and rounded to x's dtype."""
    x = np.asarray(x)
    flat = x.reshape(-1)
    out = np.empty_like(flat)
    for start in range(0, flat.size, _GELU_BLOCK):
        v = flat[start:start + _GELU_BLOCK].astype(np.float64)
        out[start:start + _GELU_BLOCK] = 0.5 * v * erfc(v * -math.sqrt(0.5))
    return out.reshape(x.shape)


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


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


def _normalize(x, mean, var, scale, bias, eps):
    mul = (1.0 / np.sqrt(var + np.float32(eps))).astype(np.float32) * scale
    return ((x - mean) * mul + bias).astype(np.float32)


def layer_norm(w: Weights, prefix: str, x: np.ndarray, eps: float = NORM_EPS) -> np.ndarray:
    mean = x.mean(-1, keepdims=True)
    var = np.maximum((x * x).mean(-1, keepdims=True) - mean * mean, 0.0)
    return _normalize(x, mean, var, _get(w, f"{prefix}/scale"), _get(w, f"{prefix}/bias"), eps)


def group_norm(w: Weights, prefix: str, x: np.ndarray, groups: int,
               eps: float = NORM_EPS) -> np.ndarray:
    """x (N, H, W, C): statistics per sample and group of C // groups channels."""
    n, h, wd, c = x.shape
    g = x.reshape(n, h, wd, groups, c // groups)
    axes = (1, 2, 4)
    mean = g.mean(axes, keepdims=True)
    var = np.maximum((g * g).mean(axes, keepdims=True) - mean * mean, 0.0)
    # on the grouped view: the per-(sample, channel) factors stay small (no full-size copies)
    scale = _get(w, f"{prefix}/scale").reshape(groups, c // groups)
    bias = _get(w, f"{prefix}/bias").reshape(groups, c // groups)
    return _normalize(g, mean, var, scale, bias, eps).reshape(x.shape)


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """lax's "SAME" padding of one spatial axis: (low, high), the odd pixel at the end."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _windows(x: np.ndarray, kh: int, kw: int, stride: int) -> np.ndarray:
    """(N, H, W, C) already padded -> (N, oh, ow, kh, kw, C) strided view (no copy)."""
    v = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(1, 2))
    return v[:, ::stride, ::stride].transpose(0, 1, 2, 4, 5, 3)


def _pad_spatial(x: np.ndarray, padding, kh: int, kw: int, stride: int, value: float = 0.0):
    if padding == "VALID":
        return x
    if padding == "SAME":
        ph, pw = same_padding(x.shape[1], kh, stride), same_padding(x.shape[2], kw, stride)
    else:
        ph = pw = (int(padding), int(padding))
    if ph == pw == (0, 0):
        return x
    return np.pad(x, ((0, 0), ph, pw, (0, 0)), constant_values=value)


def conv2d(w: Weights, prefix: str, x: np.ndarray, stride: int = 1, padding="SAME",
           bias: bool = True) -> np.ndarray:
    """nn.Conv on NHWC with an HWIO kernel: im2col, then one GEMM."""
    kernel = _get(w, f"{prefix}/kernel")
    kh, kw, cin, cout = kernel.shape
    x = _pad_spatial(x, padding, kh, kw, stride)
    if kh == kw == 1:
        cols = x[:, ::stride, ::stride]
    else:
        cols = _windows(x, kh, kw, stride)
    n, oh, ow = cols.shape[:3]
    y = cols.reshape(n * oh * ow, kh * kw * cin) @ kernel.reshape(kh * kw * cin, cout)
    y = y.reshape(n, oh, ow, cout)
    if bias:
        y += _get(w, f"{prefix}/bias")
    return y


def max_pool_same(x: np.ndarray, window: int, stride: int) -> np.ndarray:
    x = _pad_spatial(x, "SAME", window, window, stride, value=-np.inf)
    return _windows(x, window, window, stride).max(axis=(3, 4))


def relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def attention(w: Weights, prefix: str, x: np.ndarray, heads: int,
              kv: np.ndarray | None = None) -> np.ndarray:
    """layers.Attention without a mask (inference never masks): (B, T, D) -> (B, T, D)."""
    kv = x if kv is None else kv
    b, t, d = x.shape
    s = kv.shape[1]
    hd = d // heads
    q = dense(w, f"{prefix}/query", x).reshape(b, t, heads, hd).transpose(0, 2, 1, 3)
    k = dense(w, f"{prefix}/key", kv).reshape(b, s, heads, hd).transpose(0, 2, 3, 1)
    v = dense(w, f"{prefix}/value", kv).reshape(b, s, heads, hd).transpose(0, 2, 1, 3)
    logits = (q @ k) * np.float32(1.0 / math.sqrt(hd))  # (B, N, T, S), scaled after q.k
    out = softmax(logits) @ v  # (B, N, T, hd)
    return dense(w, f"{prefix}/out", out.transpose(0, 2, 1, 3).reshape(b, t, d))


def encoder_layer(w: Weights, prefix: str, x: np.ndarray, heads: int) -> np.ndarray:
    x = x + attention(w, f"{prefix}/attention", layer_norm(w, f"{prefix}/norm1", x), heads)
    h = layer_norm(w, f"{prefix}/norm2", x)
    return x + dense(w, f"{prefix}/mlp/fc2", relu(dense(w, f"{prefix}/mlp/fc1", h)))


def decoder_layer(w: Weights, prefix: str, x: np.ndarray, memory: np.ndarray,
                  heads: int) -> np.ndarray:
    x = x + attention(w, f"{prefix}/self_attention", layer_norm(w, f"{prefix}/norm1", x), heads)
    x = x + attention(w, f"{prefix}/cross_attention", layer_norm(w, f"{prefix}/norm2", x), heads,
                      kv=memory)
    h = layer_norm(w, f"{prefix}/norm3", x)
    return x + dense(w, f"{prefix}/mlp/fc2", relu(dense(w, f"{prefix}/mlp/fc1", h)))


# ------------------------------------------------------------------------------------- backbones

def _count(w: Weights, pattern: str) -> int:
    """How many consecutive `pattern.format(i)` prefixes the weights hold."""
    n = 0
    while any(k.startswith(pattern.format(n) + "/") for k in w):
        n += 1
    return n


def small_cnn(w: Weights, x: np.ndarray, prefix: str = "backbone") -> np.ndarray:
    n_convs = _count(w, f"{prefix}/conv{{}}")
    if n_convs == 0:
        raise KeyError(f"policy weights: no {prefix}/conv0 (a small_cnn backbone)")
    for i in range(n_convs):
        x = conv2d(w, f"{prefix}/conv{i}", x, stride=2)
        groups = min(SMALL_CNN_MAX_GROUPS, x.shape[-1])
        x = relu(group_norm(w, f"{prefix}/norm{i}", x, groups))
    return x


def _basic_block(w: Weights, prefix: str, x: np.ndarray, stride: int) -> np.ndarray:
    h = conv2d(w, f"{prefix}/conv1", x, stride, bias=False)
    h = relu(group_norm(w, f"{prefix}/norm1", h, RESNET_GROUPS))
    h = conv2d(w, f"{prefix}/conv2", h, 1, bias=False)
    h = group_norm(w, f"{prefix}/norm2", h, RESNET_GROUPS)
    if f"{prefix}/down/kernel" in w:
        x = conv2d(w, f"{prefix}/down", x, stride, bias=False)
        x = group_norm(w, f"{prefix}/down_norm", x, RESNET_GROUPS)
    return relu(x + h)


def resnet18(w: Weights, x: np.ndarray, prefix: str = "backbone") -> np.ndarray:
    x = conv2d(w, f"{prefix}/stem", x, stride=2, padding=3, bias=False)
    x = relu(group_norm(w, f"{prefix}/stem_norm", x, RESNET_GROUPS))
    x = max_pool_same(x, 3, 2)
    for stage in range(len(RESNET_STAGES)):
        for block in range(2):
            stride = 2 if stage > 0 and block == 0 else 1
            x = _basic_block(w, f"{prefix}/layer{stage + 1}_{block}", x, stride)
    return x


def dinov2(w: Weights, x: np.ndarray, prefix: str = "backbone",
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
    t = t + positions
    depth = _count(w, f"{prefix}/layer_{{}}")
    for i in range(depth):
        p = f"{prefix}/layer_{i}"
        hdn = attention(w, f"{p}/attention", layer_norm(w, f"{p}/norm1", t), VIT_HEADS)
        t = t + hdn * _get(w, f"{p}/layer_scale1/lambda1")
        hdn = gelu(dense(w, f"{p}/fc1", layer_norm(w, f"{p}/norm2", t)))
        t = t + dense(w, f"{p}/fc2", hdn) * _get(w, f"{p}/layer_scale2/lambda1")
    t = layer_norm(w, f"{prefix}/layernorm", t)
    return t[:, 1:].reshape(n, gh, gw, d)


def backbone_features(w: Weights, backbone: str, images_uint8: np.ndarray) -> np.ndarray:
    """(B, n_cam, H, W, 3) uint8 -> (B, n_cam, h, w, C) float32."""
    b, n = images_uint8.shape[:2]
    x = transforms.imagenet_normalize(images_uint8.reshape(b * n, *images_uint8.shape[2:]), np)
    if backbone == "small_cnn":
        f = small_cnn(w, x)
    elif backbone == "resnet18":
        f = resnet18(w, x)
    elif backbone == "vit_s14":
        f = dinov2(w, x, positions=w.get(VIT_POSITIONS_KEY))
    else:
        raise ValueError(f"unknown backbone {backbone!r}: expected small_cnn, resnet18 or vit_s14")
    return f.reshape(b, n, *f.shape[1:])


# ---------------------------------------------------------------------------------------- ACT

def forward(weights: Weights, cfg: Mapping, state: np.ndarray, ft: np.ndarray,
            images_uint8: np.ndarray) -> np.ndarray:
    """ACT inference (z = 0): normalized state (B, state_dim), F/T (B, ft_dim), images
    (B, n_cam, H, W, 3) uint8 -> normalized action chunk (B, chunk, action_dim) float32.

    `cfg` is the ACTConfig as a dict (hidden, heads, enc_layers, dec_layers, chunk, state_dim,
    ft_dim, action_dim, n_cameras, backbone).
    """
    w = weights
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
    tokens = (tokens + (pos[None] + cam)).reshape(b, n * fh * fw, hidden)

    # z = 0: the latent token is latent_proj's bias (0 @ kernel adds exactly nothing).
    latent = np.broadcast_to(_get(w, "latent_proj/bias"), (b, hidden))
    head = np.stack([latent, dense(w, "proprio_proj", proprio)], axis=1)
    head = head + _get(w, "token_type/embedding")[None, :2]
    memory = np.concatenate([head, tokens], axis=1)
    for i in range(int(cfg["enc_layers"])):
        memory = encoder_layer(w, f"enc_layer_{i}", memory, heads)
    memory = layer_norm(w, "enc_norm", memory)

    queries = _get(w, "queries/embedding")[: int(cfg["chunk"])]
    x = np.broadcast_to(queries, (b, *queries.shape))
    for i in range(int(cfg["dec_layers"])):
        x = decoder_layer(w, f"dec_layer_{i}", x, memory, heads)
    return dense(w, "action_head", layer_norm(w, "dec_norm", x)).astype(np.float32)


# ------------------------------------------------------------------------------- export format

FORMAT_NAME = "jaxact-policy"
FORMAT_VERSION = 1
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
    return weights, meta


def _float32_stats(stats: Mapping[str, normalize.Stats]) -> dict[str, normalize.Stats]:
    """Statistics as float32 arrays, as the JAX policy holds them (so both normalize alike)."""
    fields = ("mean", "std", "min", "max", "q01", "q99")
    return {k: dataclasses.replace(v, **{f: np.asarray(getattr(v, f), np.float32) for f in fields})
            for k, v in stats.items()}


def chain_from_meta(meta: Mapping[str, Any], where: str = "policy export") -> transforms.Chain:
    c = transforms.Chain.from_meta(meta["chain"], where=where)
    return dataclasses.replace(c, stats=_float32_stats(c.stats))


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
        try:
            with open(path, "rb") as f:
                magic = f.read(4)
        except FileNotFoundError:
            raise ValueError(f"{path}: no such file") from None
        except OSError as e:  # a directory, no permission, ...
            raise ValueError(f"{path}: cannot read a policy export from it ({e.strerror})") from None
        if magic == b"PK\x03\x04":  # a zip: the npz format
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
        weights = dict(weights)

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
            raise ValueError(f"{self.source}: the network does not run on its weights and "
                             f"act_config (an inconsistent export? re-export it): "
                             f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from None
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
