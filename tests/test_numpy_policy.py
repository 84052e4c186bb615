"""The numpy ACT forward pass against the Flax model (CPU, highest matmul precision), for every
backbone, plus its numerical pieces (erf, SAME padding, norms, pooling) against their JAX
counterparts on their own."""

import math

import jaxact  # noqa: F401  (XLA flags before jax)
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact import numpy_policy as npp, transforms
from jaxact.export import flatten_params, inference_weights
from jaxact.models import ACT, ACTConfig, init_params
from jaxact.models import backbones as bb

TOL = 1e-5  # absolute, on normalized actions of order 1 (measured: <= 1.6e-6 at |a| <= 3.4)

CONFIGS = {
    # name: (config, image (H, W)); odd and non-square sizes exercise the asymmetric padding
    # the paper's decoder depth (9) at a tiny width
    "small_cnn": (ACTConfig(hidden=16, ff=32, heads=2, enc_layers=2, dec_layers=9, cvae_layers=1,
                            latent=4, chunk=5, backbone="small_cnn", dropout=0.0), (30, 34)),
    "resnet18": (ACTConfig(hidden=64, ff=128, heads=4, enc_layers=1, dec_layers=2, cvae_layers=1,
                           latent=8, chunk=6, backbone="resnet18", dropout=0.0), (36, 44)),
    "resnet18_s16": (ACTConfig(hidden=32, ff=64, heads=4, enc_layers=1, dec_layers=1,
                               cvae_layers=1, latent=4, chunk=3, backbone="resnet18_s16",
                               dropout=0.0), (34, 30)),
    "vit_s14": (ACTConfig(hidden=32, ff=64, heads=4, enc_layers=1, dec_layers=2, cvae_layers=1,
                          latent=8, chunk=4, backbone="vit_s14", dropout=0.0), (42, 28)),
}


def test_every_flax_backbone_has_a_numpy_forward_and_a_parity_config():
    """The numpy policy's backbone table and the parity configs above name exactly the Flax
    model's backbones: a new one cannot be trained and then fail to export."""
    assert list(npp.BACKBONE_FORWARD) == list(bb.BACKBONES) == list(CONFIGS)
    with pytest.raises(ValueError, match=r"unknown backbone 'resnet50': expected one of "
                                         r"\['small_cnn', 'resnet18', 'resnet18_s16', 'vit_s14'\]"):
        npp.backbone_features({}, "resnet50", np.zeros((1, 1, 4, 4, 3), np.uint8))


def randomized(params, seed):
    """Every leaf moved off its initial value (zero-init norm scales and heads would otherwise
    hide whole branches from the comparison)."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    rng = np.random.default_rng(seed)
    out = [np.asarray(x) + rng.standard_normal(x.shape).astype(np.float32)
           * np.float32(0.5 * max(float(np.std(x)), 0.1)) for x in leaves]
    return jax.tree_util.tree_unflatten(tree, [jnp.asarray(x, jnp.float32) for x in out])


def random_inputs(cfg, image_size, batch, seed):
    r = np.random.default_rng(seed)
    return (r.standard_normal((batch, cfg.state_dim)).astype(np.float32),
            r.standard_normal((batch, cfg.ft_dim)).astype(np.float32),
            r.integers(0, 256, (batch, cfg.n_cameras, *image_size, 3), dtype=np.uint8))


@pytest.fixture(scope="session")
def act_models():
    """name -> (cfg, image_size, params, jitted Flax inference); built lazily, once."""
    cache = {}

    def get(name):
        if name not in cache:
            cfg, size = CONFIGS[name]
            params = randomized(init_params(cfg, 0, size), seed=1)
            with jax.default_matmul_precision("highest"):
                infer = jax.jit(lambda p, b: ACT(cfg).apply({"params": p}, b, train=False)[0])
            cache[name] = cfg, size, params, infer
        return cache[name]

    return get


def flax_actions(infer, params, state, ft, images):
    with jax.default_matmul_precision("highest"):
        return np.asarray(infer(params, {"state": state, "ft": ft, "images": images}))


@pytest.mark.parametrize("name", list(CONFIGS))
def test_forward_matches_flax(act_models, name):
    cfg, size, params, infer = act_models(name)
    weights = inference_weights(params, cfg, size)
    state, ft, images = random_inputs(cfg, size, batch=2, seed=3)
    want = flax_actions(infer, params, state, ft, images)
    got = npp.forward(weights, vars(cfg), state, ft, images)
    assert got.shape == (2, cfg.chunk, cfg.action_dim) and got.dtype == np.float32
    assert np.abs(want).max() > 0.3  # outputs of order 1, not a degenerate all-zero net
    err = np.abs(got - want).max()
    assert err <= TOL, f"{name}: max |numpy - flax| = {err:.2e}"


def test_forward_reads_no_training_only_weights(act_models):
    cfg, size, params, _ = act_models("small_cnn")
    weights = inference_weights(params, cfg, size)
    assert not [k for k in weights if k.startswith(("cvae_", "latent_head"))]
    del weights["proprio_proj/kernel"]
    with pytest.raises(KeyError, match="proprio_proj/kernel"):
        npp.forward(weights, vars(cfg), *random_inputs(cfg, size, 1, 0))


@pytest.mark.parametrize("name", list(CONFIGS))
def test_prepared_weights_answer_every_query_as_a_fresh_forward(act_models, name):
    """prepare() once, as NumpyPolicy does at load, then queries of other inputs and batch
    sizes: each is bit-identical to a forward that prepares afresh (the work arrays reused
    between queries carry nothing over, also when a batch size changes their shapes)."""
    cfg, size, params, _ = act_models(name)
    weights = inference_weights(params, cfg, size)
    prepared = npp.prepare(weights, vars(cfg))
    assert npp.prepare(prepared, vars(cfg)) is prepared
    for batch, seed in ((2, 3), (1, 4), (2, 5)):
        inputs = random_inputs(cfg, size, batch, seed)
        np.testing.assert_array_equal(npp.forward(prepared, vars(cfg), *inputs),
                                      npp.forward(weights, vars(cfg), *inputs))


# ------------------------------------------------------------------------------------- pieces

def test_erfc_and_gelu_match_math_and_jax():
    x = np.concatenate([np.linspace(-10, 10, 20001), [-1.0, 1.0, 0.0, -8.0, 8.0, 30.0, -30.0]])
    want = np.array([math.erfc(v) for v in x])
    np.testing.assert_allclose(npp.erfc(x), want, rtol=1e-14, atol=1.2e-29)
    np.testing.assert_allclose(npp.erf(x), [math.erf(v) for v in x], rtol=0, atol=1e-15)
    xf = x.astype(np.float32)
    jax_gelu = np.asarray(jax.nn.gelu(jnp.asarray(xf), approximate=False))
    exact = np.array([0.5 * v * math.erfc(-v / math.sqrt(2)) for v in xf.astype(np.float64)])
    got = npp.gelu(xf)
    assert got.dtype == np.float32
    # ours is exact to float32 rounding; XLA's float32 erfc is within a few ulp of it
    np.testing.assert_allclose(got, exact, rtol=1e-7, atol=1e-30)
    np.testing.assert_allclose(got, jax_gelu, rtol=0, atol=2e-6)


@pytest.mark.parametrize("size,kernel,stride", [(32, 3, 2), (15, 3, 2), (30, 3, 2), (5, 1, 2),
                                                (7, 7, 2), (9, 3, 1), (4, 3, 3)])
def test_same_padding_is_lax(size, kernel, stride):
    want = jax.lax.padtype_to_pads((size,), (kernel,), (stride,), "SAME")[0]
    assert npp.same_padding(size, kernel, stride) == tuple(want)


def _module_vs_numpy(module, x, numpy_fn, seed=0):
    variables = module.init(jax.random.PRNGKey(seed), jnp.asarray(x))
    params = randomized(variables["params"], seed)
    want = np.asarray(module.apply({"params": params}, jnp.asarray(x)))
    flat = {f"m/{k}": v for k, v in flatten_params(params).items()}
    return numpy_fn(flat, x), want


@pytest.mark.parametrize("stride,padding,hw", [(2, "SAME", (15, 10)), (1, "SAME", (6, 7)),
                                               (2, 3, (13, 12)), (14, "VALID", (28, 42))])
def test_conv_matches_flax(stride, padding, hw):
    k = 14 if padding == "VALID" else (7 if padding == 3 else 3)
    x = np.random.default_rng(0).standard_normal((2, *hw, 5)).astype(np.float32)
    conv = nn.Conv(6, (k, k), (stride, stride), padding=padding)
    with jax.default_matmul_precision("highest"):
        got, want = _module_vs_numpy(conv, x, lambda w, x: npp.conv2d(w, "m", x, stride, padding))
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5)


def test_norms_and_max_pool_match_flax():
    # an offset mean makes the fast-variance formula's rounding visible if it were different
    x = (np.random.default_rng(1).standard_normal((2, 5, 7, 64)) * 3 + 2).astype(np.float32)
    got, want = _module_vs_numpy(nn.GroupNorm(num_groups=32), x,
                                 lambda w, x: npp.group_norm(w, "m", x, 32))
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-6)
    got, want = _module_vs_numpy(nn.LayerNorm(epsilon=1e-6), x,
                                 lambda w, x: npp.layer_norm(w, "m", x))
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-6)
    pooled = np.asarray(nn.max_pool(jnp.asarray(x), (3, 3), (2, 2), padding="SAME"))
    np.testing.assert_array_equal(npp.max_pool_same(x, 3, 2), pooled)
    np.testing.assert_array_equal(npp.max_pool_same(-np.abs(x), 3, 2),
                                  nn.max_pool(-jnp.abs(jnp.asarray(x)), (3, 3), (2, 2), "SAME"))


def test_architecture_constants_match_the_flax_modules():
    vit = bb.DinoV2()
    assert (npp.VIT_HEADS, npp.VIT_PATCH) == (vit.heads, vit.patch)
    images = np.random.default_rng(0).integers(0, 256, (2, 4, 4, 3), dtype=np.uint8)
    # the chain's ImageNet scaling with xp=numpy vs the model's under jit: XLA folds the
    # divisions into multiplications by reciprocals, a few float32 ulp apart
    want = jax.jit(lambda i: bb.preprocess_images(i, jnp.float32))(images)
    np.testing.assert_allclose(transforms.imagenet_normalize(images, np), want, rtol=0, atol=1e-6)
