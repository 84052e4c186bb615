"""ACT: shapes, the zero latent at inference, every decoder layer shaping the output, padding,
and the loss terms against formulas computed independently in numpy."""

import dataclasses

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models import ACT, ACTConfig, act_loss, init_params, kl_divergence, masked_l1

# The act config of tests/test_train_run.py's runs: one compiled initialiser serves both.
CFG = ACTConfig(hidden=32, ff=64, heads=4, enc_layers=1, dec_layers=2, cvae_layers=1, latent=8,
                chunk=8, n_cameras=3, backbone="small_cnn", freeze_backbone=True, dropout=0.0)
B, HW = 3, 32


def _batch(seed=0):
    r = np.random.default_rng(seed)
    mask = np.ones((B, CFG.chunk), bool)
    mask[1, 5:] = False  # sample 1: its episode ends after 5 steps
    return {
        "images": jnp.asarray(r.integers(0, 256, (B, 3, HW, HW, 3)), jnp.uint8),
        "state": jnp.asarray(r.standard_normal((B, 10)), jnp.float32),
        "ft": jnp.asarray(r.standard_normal((B, 6)), jnp.float32),
        "actions": jnp.asarray(r.standard_normal((B, CFG.chunk, 10)), jnp.float32),
        "action_mask": jnp.asarray(mask),
    }


@pytest.fixture(scope="module")
def model():
    params = init_params(CFG, 0, (HW, HW))
    rngs = {"dropout": jax.random.PRNGKey(1), "latent": jax.random.PRNGKey(2)}
    train = jax.jit(lambda p, b: ACT(CFG).apply({"params": p}, b, train=True, rngs=rngs))
    infer = jax.jit(lambda p, b: ACT(CFG).apply({"params": p}, b, train=False))
    latent = lambda p, b: train(p, b)[1:]  # noqa: E731  (mu, logvar of the CVAE encoder)
    return params, train, infer, latent


def test_shapes_train_and_inference(model):
    params, train, infer, _ = model
    pred, mu, logvar = train(params, _batch())
    assert pred.shape == (B, CFG.chunk, 10) and pred.dtype == jnp.float32
    assert mu.shape == logvar.shape == (B, CFG.latent)
    assert bool(jnp.isfinite(pred).all())
    pred_i, mu_i, lv_i = infer(params, _batch())
    assert pred_i.shape == (B, CFG.chunk, 10)
    np.testing.assert_array_equal(mu_i, 0.0)
    np.testing.assert_array_equal(lv_i, 0.0)


def test_inference_ignores_the_action_chunk_latent_is_zero(model):
    params, _, infer, _ = model
    b = _batch()
    other = {**b, "actions": b["actions"] * 7 + 3, "action_mask": jnp.ones_like(b["action_mask"])}
    np.testing.assert_array_equal(infer(params, b)[0], infer(params, other)[0])


def _perturb(params, layer, scale=0.5):
    leaves, tdef = jax.tree_util.tree_flatten(params[layer])
    keys = jax.random.split(jax.random.PRNGKey(9), len(leaves))
    leaves = [x + scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)]
    return {**params, layer: jax.tree_util.tree_unflatten(tdef, leaves)}


@pytest.mark.parametrize("layer", ["dec_layer_0", "dec_layer_1", "enc_layer_0"])
def test_every_decoder_layer_changes_the_output(model, layer):
    # The original ACT read only the first decoder layer's output; here the last one (and every
    # one before it) must shape the prediction.
    params, _, infer, _ = model
    b = _batch()
    base = infer(params, b)[0]
    changed = infer(_perturb(params, layer), b)[0]
    assert float(jnp.abs(changed - base).max()) > 1e-3


def test_cvae_encoder_ignores_padded_actions(model):
    params, _, _, latent = model
    params = _perturb(params, "latent_head")  # zero-initialised: give it weights to show
    b = _batch()
    mu, logvar = latent(params, b)
    assert float(jnp.abs(mu).max()) > 1e-3
    acts = np.array(b["actions"])
    acts[1, 5:] = 1e3  # padding of sample 1: must not be attended to
    mu2, lv2 = latent(params, {**b, "actions": jnp.asarray(acts)})
    np.testing.assert_allclose(mu2, mu, atol=1e-5)
    np.testing.assert_allclose(lv2, logvar, atol=1e-5)
    acts[1, 2] = 1e3  # a real step of sample 1: must matter
    mu3, _ = latent(params, {**b, "actions": jnp.asarray(acts)})
    assert float(jnp.abs(mu3[1] - mu[1]).max()) > 1e-3


def test_latent_head_starts_at_the_prior(model):
    params, _, _, latent = model
    mu, logvar = latent(params, _batch())
    np.testing.assert_allclose(mu, 0.0, atol=1e-6)
    np.testing.assert_allclose(logvar, 0.0, atol=1e-6)


def test_loss_terms_match_numpy_formulas():
    r = np.random.default_rng(3)
    pred = r.standard_normal((4, 6, 10)).astype(np.float32)
    target = r.standard_normal((4, 6, 10)).astype(np.float32)
    mask = r.random((4, 6)) > 0.3
    mu = r.standard_normal((4, 5)).astype(np.float32)
    logvar = r.standard_normal((4, 5)).astype(np.float32) * 0.5
    l1 = np.mean([np.abs(pred[i, t] - target[i, t]).mean()
                  for i in range(4) for t in range(6) if mask[i, t]])
    np.testing.assert_allclose(masked_l1(pred, target, mask), l1, rtol=1e-5)
    # KL(N(mu, s^2) || N(0, 1)) = 0.5 (s^2 + mu^2 - 1 - log s^2), per dim, summed, batch mean.
    var = np.exp(logvar)
    kl = np.mean(np.sum(0.5 * (var + mu**2 - 1 - logvar), axis=1))
    np.testing.assert_allclose(kl_divergence(mu, logvar), kl, rtol=1e-5)
    loss, m = act_loss(jnp.asarray(pred), mu, logvar, {"actions": target, "action_mask": mask}, 10.0)
    np.testing.assert_allclose(loss, l1 + 10 * kl, rtol=1e-5)
    np.testing.assert_allclose(m["l1"], l1, rtol=1e-5)


# ------------------------------------------------------------------ dropout > 0 (issue 18)
CFG_DROP = dataclasses.replace(CFG, dropout=0.3)  # the same params as CFG: dropout has none


@pytest.fixture(scope="module")
def dropout_model(model):
    params = model[0]
    train = jax.jit(lambda p, b, d: ACT(CFG_DROP).apply(
        {"params": p}, b, train=True, rngs={"dropout": d, "latent": jax.random.PRNGKey(2)}))
    infer = jax.jit(lambda p, b, d: ACT(CFG_DROP).apply(
        {"params": p}, b, train=False, rngs={"dropout": d}))
    return params, train, infer


def test_no_dropout_at_inference(model, dropout_model):
    """With dropout 0.3, inference (train=False) ignores the dropout rng and equals the
    dropout-free model bit for bit; training draws a different mask per rng."""
    params, train, infer = dropout_model
    b = _batch()
    # rbg keys: threefry's dropout-mask kernels take minutes to compile on a loaded 2-core CPU.
    k1, k2 = jax.random.key(11, impl="rbg"), jax.random.key(12, impl="rbg")
    a1, a2 = infer(params, b, k1)[0], infer(params, b, k2)[0]
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(a1, model[2](params, b)[0])  # CFG's inference, dropout 0.0
    t1, t1_again, t2 = train(params, b, k1)[0], train(params, b, k1)[0], train(params, b, k2)[0]
    np.testing.assert_array_equal(t1, t1_again)  # the same rng, the same mask
    assert float(jnp.abs(t1 - t2).max()) > 1e-3  # another rng, another mask
    # Dropout is really applied while training: it differs from the dropout-free forward pass
    # with the same latent draw.
    t0 = model[1](params, b)[0]
    assert float(jnp.abs(t1 - t0).max()) > 1e-3


# ------------------------------------------------------- the paper's 9 decoder layers (tiny)
CFG_9 = ACTConfig(hidden=16, ff=32, heads=2, enc_layers=1, dec_layers=9, cvae_layers=1, latent=4,
                  chunk=4, n_cameras=3, backbone="small_cnn", freeze_backbone=True, dropout=0.0)


def _random_params(cfg, image_hw, seed=0):
    """Params of `cfg` with random values, shaped by tracing ACT.init (no compile: a real init
    of a 9-layer model costs ~20 s of XLA compile on a loaded 2-core CPU)."""
    batch = {"images": jnp.zeros((1, cfg.n_cameras, *image_hw, 3), jnp.uint8),
             "state": jnp.zeros((1, 10)), "ft": jnp.zeros((1, 6)),
             "actions": jnp.zeros((1, cfg.chunk, 10)), "action_mask": jnp.ones((1, cfg.chunk), bool)}
    shapes = jax.eval_shape(lambda: ACT(cfg).init(
        {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1),
         "latent": jax.random.PRNGKey(2)}, batch, train=True))["params"]
    rng = np.random.default_rng(seed)

    def fill(path, x):
        noise = rng.standard_normal(x.shape).astype(np.float32)
        return 1.0 + 0.1 * noise if path[-1].key == "scale" else 0.2 * noise  # norms near 1

    return jax.tree_util.tree_map_with_path(fill, shapes)


def test_nine_decoder_layers_run_and_every_one_shapes_the_output():
    b = {k: (v[:, :, :16, :16] if k == "images" else v[:, :CFG_9.chunk] if k in (
        "actions", "action_mask") else v) for k, v in _batch(5).items()}
    params = _random_params(CFG_9, (16, 16))
    assert sorted(k for k in params if k.startswith("dec_layer_")) == [
        f"dec_layer_{i}" for i in range(9)]
    infer = jax.jit(lambda p: ACT(CFG_9).apply({"params": p}, b, train=False)[0])
    base = infer(params)
    assert base.shape == (B, CFG_9.chunk, 10) and bool(jnp.isfinite(base).all())
    rng = np.random.default_rng(1)
    for i in range(9):  # the output is read after the last layer, and every layer shapes it
        layer = jax.tree_util.tree_map(lambda x: x + 0.5 * rng.standard_normal(x.shape, np.float32),
                                       params[f"dec_layer_{i}"])
        assert float(jnp.abs(infer({**params, f"dec_layer_{i}": layer}) - base).max()) > 1e-4, i


def test_an_abstract_init_first_leaves_the_real_init_working():
    """The policy checks restored weights against jax.eval_shape(init_params) before a
    feedback round trains (init_params for real, same config, same process). The cached
    initialiser used to keep the zero batch it built under that trace: UnexpectedTracerError."""
    cfg = dataclasses.replace(CFG, latent=6)  # a config no other test has initialised yet
    abstract = jax.eval_shape(lambda: init_params(cfg, 0, (HW, HW)))
    real = init_params(cfg, 0, (HW, HW))
    assert jax.tree_util.tree_structure(abstract) == jax.tree_util.tree_structure(real)
    for a, r in zip(jax.tree_util.tree_leaves(abstract), jax.tree_util.tree_leaves(real)):
        assert a.shape == r.shape and np.isfinite(np.asarray(r)).all()
