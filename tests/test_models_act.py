"""ACT: shapes, the zero latent at inference, every decoder layer shaping the output, padding,
and the loss terms against formulas computed independently in numpy."""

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
