"""ACT (Zhao et al. 2023) in Flax linen: a CVAE over action chunks with a transformer policy.

    CVAE encoder   [CLS, state, a_t..a_{t+H-1}] (padding masked) -> CLS -> (mu, logvar) -> z
    image tokens   backbone(images of every camera) -> 1x1 projection + 2-D sin/cos position
                   + learned camera embedding
    encoder        [proj(z), proj(state ++ F/T), image tokens] -> memory
    decoder        H learned queries -> N decoder layers, applied one after the other; the LAST
                   layer's output (after a final norm) is the action chunk. (The original ACT
                   code stacked its decoder outputs and read index 0, i.e. only the first
                   layer ever shaped the prediction; here every layer does.)

At inference (`train=False`) the CVAE encoder is skipped and z = 0.
Encodings that hide the state (chunk zeroes the rails, statefree everything) still feed the
state token: it is simply zero, so one architecture serves all encodings.
Pre-norm transformer layers with a final norm (stable without warm-up tricks at depth 9).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxact.models.backbones import BACKBONES, make_backbone, preprocess_images
from jaxact.models.layers import DecoderLayer, EncoderLayer, sinusoidal_1d, sinusoidal_2d


def _hp(default, help: str, **kw):
    """An ACTConfig hyperparameter: its default (the seed paper's model) and its description,
    which `jaxact.config.TrainConfig` shows as the flag's help (with `choices`, if any)."""
    return dataclasses.field(default=default, metadata={"help": help, **kw})


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """The model. The defaults are the seed paper's (§IV; the `paper` training preset takes its
    model from them); `jaxact.config.TrainConfig` exposes every field as a flag except those
    fixed by the data (dims, cameras) and by --precision (dtype, matmul_precision)."""

    hidden: int = _hp(512, "transformer width")
    ff: int = _hp(3200, "feed-forward width")
    heads: int = _hp(8, "attention heads")
    enc_layers: int = _hp(4, "policy encoder layers")
    dec_layers: int = _hp(9, "decoder layers (all of them shape the output)")
    cvae_layers: int = _hp(4, "CVAE encoder layers")
    latent: int = _hp(32, "CVAE latent size")
    chunk: int = _hp(100, "actions per chunk")
    state_dim: int = 10
    ft_dim: int = 6
    action_dim: int = 10
    n_cameras: int = 3
    backbone: str = _hp("vit_s14", "vision backbone", choices=BACKBONES)
    freeze_backbone: bool = _hp(True, "keep the backbone's weights fixed (stop_gradient + no "
                                "update)")
    dropout: float = _hp(0.1, "dropout in the transformer layers")
    dtype: str = "float32"  # compute dtype; params are always float32
    # jax.default_matmul_precision of every dot/conv of the forward (and so of its backward)
    # for float32 operands: "highest" = true FP32; "default" = the backend's default, which on
    # NVIDIA GPUs runs float32 dots and convolutions as TF32 (on the CPU it is FP32).
    # Checkpoints written before this field existed trained with "default".
    matmul_precision: str = "default"

    def __post_init__(self):
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"ACTConfig.dtype {self.dtype!r}: expected 'float32' or 'bfloat16'")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError(f"ACTConfig.matmul_precision {self.matmul_precision!r}: expected "
                             f"one of {list(MATMUL_PRECISIONS)}")

    @property
    def compute_dtype(self):
        return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[self.dtype]

    def precision_scope(self):
        """Context for tracing this model: its matmul precision (a no-op for "default",
        which leaves the HLO exactly as before the field existed)."""
        if self.matmul_precision == "default":
            return contextlib.nullcontext()
        return jax.default_matmul_precision(self.matmul_precision)


# jax.default_matmul_precision names (jax's legacy ones; "float32" == "highest").
MATMUL_PRECISIONS = ("default", "high", "highest", "tensorfloat32", "float32")


class ACT(nn.Module):
    cfg: ACTConfig

    def setup(self):
        c, dt = self.cfg, self.cfg.compute_dtype
        self.backbone = make_backbone(c.backbone, dt)
        self.feature_proj = nn.Dense(c.hidden, dtype=dt, name="feature_proj")
        self.camera_embed = nn.Embed(c.n_cameras, c.hidden, name="camera_embed")
        # CVAE encoder
        self.cvae_cls = self.param("cvae_cls", nn.initializers.normal(0.02), (1, 1, c.hidden))
        self.cvae_state_proj = nn.Dense(c.hidden, dtype=dt)
        self.cvae_action_proj = nn.Dense(c.hidden, dtype=dt)
        self.cvae_layers = [EncoderLayer(c.hidden, c.heads, c.ff, c.dropout, dt,
                                         name=f"cvae_layer_{i}") for i in range(c.cvae_layers)]
        self.cvae_norm = nn.LayerNorm(dtype=dt)
        # Zero-init: the posterior starts as the prior (KL = 0) instead of a KL spike that
        # dwarfs the L1 term for the first hundreds of steps.
        self.latent_head = nn.Dense(2 * c.latent, dtype=jnp.float32,
                                    kernel_init=nn.initializers.zeros)
        # policy encoder / decoder
        self.latent_proj = nn.Dense(c.hidden, dtype=dt)
        self.proprio_proj = nn.Dense(c.hidden, dtype=dt)
        self.token_type = nn.Embed(2, c.hidden, name="token_type")  # latent, proprio positions
        self.enc_layers = [EncoderLayer(c.hidden, c.heads, c.ff, c.dropout, dt,
                                        name=f"enc_layer_{i}") for i in range(c.enc_layers)]
        self.enc_norm = nn.LayerNorm(dtype=dt)
        self.queries = nn.Embed(c.chunk, c.hidden, name="queries")
        self.dec_layers = [DecoderLayer(c.hidden, c.heads, c.ff, c.dropout, dt,
                                        name=f"dec_layer_{i}") for i in range(c.dec_layers)]
        self.dec_norm = nn.LayerNorm(dtype=dt)
        self.action_head = nn.Dense(c.action_dim, dtype=jnp.float32)

    # ---------------------------------------------------------------- pieces (also used alone)
    def image_features(self, images):
        """(B, n_cam, H, W, 3) uint8 -> backbone features (B, n_cam, h, w, C)."""
        b, n = images.shape[:2]
        x = preprocess_images(images.reshape(b * n, *images.shape[2:]), self.cfg.compute_dtype)
        with self.cfg.precision_scope():
            f = self.backbone(x)
        if self.cfg.freeze_backbone:
            f = jax.lax.stop_gradient(f)
        return f.reshape(b, n, *f.shape[1:])

    def image_tokens(self, features):
        b, n, h, w, _ = features.shape
        if n != self.cfg.n_cameras:
            raise ValueError(f"ACT built for {self.cfg.n_cameras} cameras got {n}")
        t = self.feature_proj(features.astype(self.cfg.compute_dtype))
        pos = jnp.asarray(sinusoidal_2d(h, w, self.cfg.hidden))
        cam = self.camera_embed(jnp.arange(n))[:, None, None, :]
        t = t + (pos[None] + cam).astype(t.dtype)
        return t.reshape(b, n * h * w, self.cfg.hidden)

    def encode_latent(self, proprio, actions, action_mask, deterministic):
        """CVAE posterior q(z | state, chunk): returns (mu, logvar), each (B, latent)."""
        c = self.cfg
        b = actions.shape[0]
        tokens = jnp.concatenate([
            jnp.broadcast_to(self.cvae_cls.astype(c.compute_dtype), (b, 1, c.hidden)),
            self.cvae_state_proj(proprio)[:, None],
            self.cvae_action_proj(actions),
        ], axis=1)
        tokens = tokens + jnp.asarray(sinusoidal_1d(tokens.shape[1], c.hidden), tokens.dtype)
        valid = jnp.concatenate([jnp.ones((b, 2), bool), action_mask.astype(bool)], axis=1)
        mask = valid[:, None, None, :]  # keys only: padded steps are never attended to
        # The same padding as lengths, for the fused attention kernel: action_mask is a prefix
        # (real steps, then the padding past the episode's end: every pipeline builds it so).
        lengths = 2 + action_mask.astype(jnp.int32).sum(axis=1)
        for layer in self.cvae_layers:
            tokens = layer(tokens, mask=mask, deterministic=deterministic, kv_lengths=lengths)
        stats = self.latent_head(self.cvae_norm(tokens[:, 0]).astype(jnp.float32))
        return stats[:, : c.latent], stats[:, c.latent:]

    def decode(self, z, proprio, features, deterministic):
        c = self.cfg
        b = z.shape[0]
        head = jnp.stack([self.latent_proj(z.astype(c.compute_dtype)),
                          self.proprio_proj(proprio.astype(c.compute_dtype))], axis=1)
        head = head + self.token_type(jnp.arange(2)).astype(head.dtype)[None]
        memory = jnp.concatenate([head, self.image_tokens(features)], axis=1)
        for layer in self.enc_layers:
            memory = layer(memory, deterministic=deterministic)
        memory = self.enc_norm(memory)
        x = jnp.broadcast_to(self.queries(jnp.arange(c.chunk)).astype(c.compute_dtype),
                             (b, c.chunk, c.hidden))
        for layer in self.dec_layers:
            x = layer(x, memory, deterministic=deterministic)
        return self.action_head(self.dec_norm(x).astype(jnp.float32))

    # --------------------------------------------------------------------------- entry point
    def __call__(self, batch, train: bool = False, features=None):
        """batch: "images" (B,n_cam,H,W,3) uint8 (or `features` from `image_features`),
        "state" (B,10), "ft" (B,6), and for training "actions" (B,H,10), "action_mask" (B,H).

        Returns (actions (B, chunk, action_dim) float32, mu, logvar); mu/logvar are zeros at
        inference. Training needs the "dropout" and "latent" rngs. "action_mask" must be a
        prefix per row (True for the real steps, then False for the padding).
        """
        with self.cfg.precision_scope():
            return self._forward(batch, train, features)

    def _forward(self, batch, train, features):
        c = self.cfg
        proprio = jnp.concatenate([batch["state"], batch["ft"]], axis=-1).astype(jnp.float32)
        if proprio.shape[-1] != c.state_dim + c.ft_dim:
            raise ValueError(f"state ++ ft must be {c.state_dim + c.ft_dim}-D, got "
                             f"{proprio.shape[-1]}")
        if features is None:
            features = self.image_features(batch["images"])
        b = proprio.shape[0]
        if train:
            mu, logvar = self.encode_latent(proprio.astype(c.compute_dtype),
                                            batch["actions"].astype(c.compute_dtype),
                                            batch["action_mask"], deterministic=False)
            eps = jax.random.normal(self.make_rng("latent"), mu.shape, jnp.float32)
            z = mu + jnp.exp(0.5 * logvar) * eps
        else:
            mu = logvar = jnp.zeros((b, c.latent), jnp.float32)
            z = mu
        actions = self.decode(z, proprio, features, deterministic=not train)
        return actions, mu, logvar


def kl_divergence(mu, logvar):
    """KL(N(mu, exp(logvar)) || N(0, 1)), summed over latent dims, averaged over the batch."""
    per_dim = -0.5 * (1 + logvar - mu**2 - jnp.exp(logvar))
    return per_dim.sum(-1).mean()


def masked_l1(pred, target, mask):
    """Mean |pred - target| over the non-padded chunk steps (mask (B, H) True = real action)."""
    m = mask.astype(jnp.float32)[..., None]
    total = jnp.maximum(m.sum() * pred.shape[-1], 1.0)
    return (jnp.abs(pred - target) * m).sum() / total


def act_loss(pred, mu, logvar, batch, kl_weight: float):
    """Returns (loss, metrics): L1 on real steps + kl_weight * KL (ACT's objective)."""
    l1 = masked_l1(pred, batch["actions"].astype(jnp.float32), batch["action_mask"])
    kl = kl_divergence(mu, logvar)
    loss = l1 + kl_weight * kl
    return loss, {"loss": loss, "l1": l1, "kl": kl}


def init_params(cfg: ACTConfig, seed: int, image_shape: tuple[int, int]):
    """Initialise ACT params for images of `image_shape` (H, W); returns the params dict.

    The initialiser draws from an "rbg" key (XLA's RngBitGenerator): compiling threefry for
    every distinct parameter shape made a CPU init take ~10x longer, and init values need no
    cross-device reproducibility (the init runs on one device; checkpoints carry the result).
    """
    p, d, l = jax.random.split(jax.random.key(int(seed), impl="rbg"), 3)
    return _init_fn(cfg, tuple(int(v) for v in image_shape))({"params": p, "dropout": d,
                                                               "latent": l})


@functools.lru_cache(maxsize=16)
def _init_fn(cfg: ACTConfig, image_shape: tuple[int, int]):
    """One compiled initialiser per (config, image size), shared by every caller."""
    h, w = image_shape
    # numpy, not jnp: this function is cached, and a first call under a trace (jax.eval_shape
    # of init_params, as the policy's weight check does) would otherwise keep tracers here.
    batch = {
        "images": np.zeros((1, cfg.n_cameras, h, w, 3), np.uint8),
        "state": np.zeros((1, cfg.state_dim), np.float32),
        "ft": np.zeros((1, cfg.ft_dim), np.float32),
        "actions": np.zeros((1, cfg.chunk, cfg.action_dim), np.float32),
        "action_mask": np.ones((1, cfg.chunk), bool),
    }
    return jax.jit(lambda rngs: ACT(cfg).init(rngs, batch, train=True)["params"])


def backbone_features(cfg: ACTConfig, params, images):
    """Backbone features of (B, n_cam, H, W, 3) uint8 images: (B, n_cam, h, w, C)."""
    return ACT(cfg).apply({"params": params}, images, method=ACT.image_features)
