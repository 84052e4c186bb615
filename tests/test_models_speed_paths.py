"""Issue 15's speed paths compute what the model computed before them.

- attention: the cuDNN branch's masking (padded keys as `key_value_seq_lengths`) against the
  boolean-mask XLA path and a numpy softmax, on CPU through XLA ("xla_seqlen"; cuDNN itself is
  GPU-only); the backend/dtype/head-dim selection and its fallback;
- a few CPU train steps of the pre-issue-15 paths and the new ones agree at dropout 0;
- the packed dropout mask keeps 1 - p of the activations, independently, like flax's, and the
  model's training loss under dropout has the same distribution on both;
- `--precision` means what it says (fp32 = matmul precision "highest" in every dot/conv of the
  step, backward included; tf32 = XLA's default; bf16 = bf16 compute);
- the benchmark's model-FLOP count (a jaxpr count) against hand formulas and XLA's own count;
- the max-pool's slices path equals flax's reduce_window max-pool, gradient ties included.
"""

import sys
from pathlib import Path

import jaxact  # noqa: F401  (XLA flags before jax)
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.config import preset
from jaxact.models import ACT, ACTConfig, init_params
from jaxact.models import layers
from jaxact.models.layers import (PackedDropout, attend, attention_path, dropout_keep_mask,
                                  speed_paths)
from jaxact.train import make_loss_fn, make_train_step

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from train_throughput import _dce, jaxpr_flops, select_variants, variants  # noqa: E402

CFG = ACTConfig(hidden=32, ff=64, heads=4, enc_layers=1, dec_layers=2, cvae_layers=1, latent=8,
                chunk=8, n_cameras=3, backbone="small_cnn", freeze_backbone=False, dropout=0.0)
B, HW = 4, 32
# The train-step comparison's model: one layer of each kind (CPU compile time), a frozen
# backbone (its backward is most of a CPU compile and has no attention or dropout).
STEP_CFG = ACTConfig(hidden=16, ff=32, heads=2, enc_layers=1, dec_layers=1, cvae_layers=1,
                     latent=4, chunk=8, n_cameras=3, backbone="small_cnn", freeze_backbone=True,
                     dropout=0.0)


def _batch(seed=0):
    r = np.random.default_rng(seed)
    mask = np.ones((B, CFG.chunk), bool)
    mask[1, 5:] = False  # episodes that end inside the chunk: padded keys in the CVAE
    mask[3, 2:] = False
    return {
        "images": jnp.asarray(r.integers(0, 256, (B, 3, HW, HW, 3)), jnp.uint8),
        "state": jnp.asarray(r.standard_normal((B, 10)), jnp.float32),
        "ft": jnp.asarray(r.standard_normal((B, 6)), jnp.float32),
        "actions": jnp.asarray(r.standard_normal((B, CFG.chunk, 10)), jnp.float32),
        "action_mask": jnp.asarray(mask),
    }


# ------------------------------------------------------------------------------ attention

def _numpy_attention(q, k, v, lengths):
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    s = np.einsum("btnh,bsnh->bnts", q, k) / np.sqrt(q.shape[-1])
    s = np.where(np.arange(k.shape[1])[None, None, None, :] < lengths[:, None, None, None],
                 s, -np.inf)
    p = np.exp(s - s.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return np.einsum("bnts,bsnh->btnh", p, v)


def test_padded_keys_as_lengths_match_the_mask_and_numpy():
    r = np.random.default_rng(1)
    q, k, v = (jnp.asarray(r.standard_normal(s), jnp.float32)
               for s in ((3, 5, 2, 8), (3, 7, 2, 8), (3, 7, 2, 8)))
    lengths = np.array([7, 4, 1], np.int32)
    mask = jnp.asarray(np.arange(7)[None, :] < lengths[:, None])[:, None, None, :]
    by_mask = attend(q, k, v, mask=mask, path="xla")
    by_lengths = attend(q, k, v, kv_lengths=jnp.asarray(lengths), path="xla_seqlen")
    np.testing.assert_allclose(by_lengths, by_mask, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(by_lengths, _numpy_attention(q, k, v, lengths), rtol=1e-5,
                               atol=1e-5)
    # Padded keys really are ignored: changing them changes nothing.
    k2 = k.at[2, 1:].set(100.0)
    np.testing.assert_allclose(attend(q, k2, v, kv_lengths=jnp.asarray(lengths),
                                      path="xla_seqlen"), by_lengths, rtol=1e-6, atol=1e-6)


def test_odd_lengths_reach_the_fused_kernel_even_and_compute_the_same(monkeypatch):
    # jax's cuDNN check refuses odd lengths in training (the ResNet18 step's 149 tokens fell
    # back on the H100): the cuDNN branch pads one query and one masked key. Same values and
    # gradients as the boolean-mask path; the kernel call sees only even lengths.
    seen = []
    real = jax.nn.dot_product_attention

    def spy(q, k, v, **kw):
        seen.append((q.shape[1], k.shape[1]))
        return real(q, k, v, **kw)

    monkeypatch.setattr(layers.jax.nn, "dot_product_attention", spy)
    r = np.random.default_rng(3)
    q, k, v = (jnp.asarray(r.standard_normal(s), jnp.float32)
               for s in ((2, 149, 2, 8), (2, 149, 2, 8), (2, 149, 2, 8)))
    g = jnp.asarray(r.standard_normal((2, 149, 2, 8)), jnp.float32)

    def loss(path, lengths, q, k, v):
        mask = (None if lengths is None or path != "xla" else
                (jnp.arange(149)[None, :] < lengths[:, None])[:, None, None, :])
        out = attend(q, k, v, mask=mask, kv_lengths=None if path == "xla" else lengths,
                     path=path)
        return jnp.sum(out * g), out

    for lengths in (None, jnp.asarray([149, 60], jnp.int32)):
        seen.clear()
        (l_pad, out_pad), g_pad = jax.value_and_grad(
            lambda *a: loss("xla_seqlen", lengths, *a), argnums=(0, 1, 2), has_aux=True)(q, k, v)
        assert seen and all(t % 2 == 0 and s % 2 == 0 for t, s in seen), seen
        (l_ref, out_ref), g_ref = jax.value_and_grad(
            lambda *a: loss("xla", lengths, *a), argnums=(0, 1, 2), has_aux=True)(q, k, v)
        assert out_pad.shape == q.shape
        np.testing.assert_allclose(out_pad, out_ref, rtol=1e-5, atol=1e-5)
        for a, b in zip(g_pad, g_ref):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # Even lengths are passed through as they are.
    seen.clear()
    attend(q[:, :148], k[:, :100], v[:, :100], path="xla_seqlen")
    assert seen == [(148, 100)]


def test_attention_path_selection_and_overrides(monkeypatch):
    bf16, f32 = jnp.bfloat16, jnp.float32
    hopper = (9, 0)
    assert attention_path(bf16, 64, compute_capability=hopper) == "cudnn"
    assert attention_path(jnp.float16, 32, compute_capability=(8, 0)) == "cudnn"
    # fp32/tf32 (cuDNN's flash attention is bf16/fp16 only), odd or large head dims, old GPUs,
    # and no GPU at all keep XLA's path.
    assert attention_path(f32, 64, compute_capability=hopper) == "xla"
    assert attention_path(bf16, 12, compute_capability=hopper) == "xla"
    assert attention_path(bf16, 256, compute_capability=hopper) == "xla"
    assert attention_path(bf16, 64, compute_capability=(7, 5)) == "xla"
    assert attention_path(bf16, 64, backend="cpu") == "xla"
    assert jax.default_backend() != "cpu" or attention_path(bf16, 64) == "xla"
    with speed_paths(attention="xla_seqlen", dropout="flax"):
        assert attention_path(bf16, 64, compute_capability=hopper) == "xla_seqlen"
        assert layers.dropout_path() == "flax"
    assert layers.dropout_path() == "packed"  # the default (see jaxact.models.layers)
    monkeypatch.setenv("JAXACT_ATTENTION", "xla")
    assert attention_path(bf16, 64, compute_capability=hopper) == "xla"
    monkeypatch.setenv("JAXACT_ATTENTION", "flash")
    with pytest.raises(ValueError, match="JAXACT_ATTENTION='flash'"):
        attention_path(bf16, 64)
    with pytest.raises(ValueError, match="expected one of"):
        with speed_paths(dropout="rbg"):
            pass


def test_a_mask_without_lengths_keeps_the_xla_path():
    # A general mask (not end-padding) cannot go to cuDNN's lengths: the module falls back.
    mod = layers.Attention(16, 2)
    x = jnp.asarray(np.random.default_rng(2).standard_normal((2, 5, 16)), jnp.float32)
    mask = jnp.asarray([[True, False, True, True, False]] * 2)[:, None, None, :]
    params = mod.init(jax.random.PRNGKey(0), x)
    with speed_paths(attention="xla_seqlen"):
        out = mod.apply(params, x, mask=mask)
    with speed_paths(attention="xla"):
        ref = mod.apply(params, x, mask=mask)
    np.testing.assert_array_equal(out, ref)
    with pytest.raises(ValueError, match="takes padding as kv_lengths"):
        attend(x.reshape(2, 5, 2, 8), x.reshape(2, 5, 2, 8), x.reshape(2, 5, 2, 8),
               mask=mask, path="cudnn")


# ------------------------------------------------------------------- train steps, dropout 0

@pytest.fixture(scope="module")
def steps_before_after():
    """Two train steps from one init on the pre-issue-15 paths and on the new ones."""
    cfg = STEP_CFG
    params = init_params(cfg, 0, (HW, HW))
    batch = _batch()
    out = {}
    for tag, paths in (("before", dict(attention="xla", dropout="flax")),
                       ("after", dict(attention="xla_seqlen", dropout="packed"))):
        # A fresh (uncached) jitted step per path: the path is read when the step is traced.
        step_fn, optimizer = make_train_step.__wrapped__(cfg, 1.0, 1e-4, 10.0, 0)
        own = jax.tree_util.tree_map(jnp.copy, params)  # the step donates its state
        state = {"step": jnp.zeros((), jnp.int32), "params": own,
                 "opt_state": optimizer(own).init(own)}
        losses = []
        with speed_paths(**paths):
            for _ in range(2):
                state, m = step_fn(state, batch, jax.random.PRNGKey(5), np.float32(1e-3))
                losses.append(float(m["loss"]))
        out[tag] = (losses, state["params"])
    return out


def test_train_steps_before_and_after_agree_at_dropout_0(steps_before_after):
    (l0, p0), (l1, p1) = steps_before_after["before"], steps_before_after["after"]
    assert l0[0] != l0[-1]  # the steps did train
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    diffs = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), p0, p1)
    assert max(jax.tree_util.tree_leaves(diffs)) < 1e-5


# ------------------------------------------------------------------------------- dropout

@pytest.mark.parametrize("path", ["packed", "flax"])
def test_dropout_keeps_1_minus_p_independently(path):
    p, shape = 0.1, (64, 96, 512)
    x = jnp.ones(shape, jnp.float32)
    mod = PackedDropout(p) if path == "packed" else nn.Dropout(p)
    call = (lambda k: mod.apply({}, x, False, rngs={"dropout": k})) if path == "packed" else \
        (lambda k: mod.apply({}, x, deterministic=False, rngs={"dropout": k}))
    y0, y1 = (np.asarray(jax.jit(call)(jax.random.PRNGKey(s))) for s in (0, 1))
    n = y0.size
    sigma = np.sqrt(p * (1 - p) / n)
    dropped = y0 == 0
    assert abs(dropped.mean() - p) < 5 * sigma
    np.testing.assert_allclose(y0[~dropped], 1 / (1 - p), rtol=1e-6)
    # Independent across neighbouring lanes (packed: one hash per 4 elements) and rows, and
    # across keys.
    for both in (dropped[..., 1:] & dropped[..., :-1], dropped[:, 1:] & dropped[:, :-1],
                 dropped & (y1 == 0)):
        assert abs(both.mean() - p * p) < 5 * np.sqrt(p * p * (1 - p * p) / both.size)
    np.testing.assert_array_equal(mod.apply({}, x, True) if path == "packed" else
                                  mod.apply({}, x, deterministic=True), x)


def test_dropout_keep_mask_fallbacks():
    key = jax.random.PRNGKey(3)
    for shape in ((1000, 3), (7,)):  # last axis not divisible by 4: one word per element
        m = np.asarray(dropout_keep_mask(key, shape, 0.25))
        assert m.shape == shape and 0.6 < m.mean() < 0.9
    typed = dropout_keep_mask(jax.random.key(3), (8, 16), 0.5)
    np.testing.assert_array_equal(typed, dropout_keep_mask(key, (8, 16), 0.5))
    rbg = np.asarray(dropout_keep_mask(jax.random.key(3, impl="rbg"), (200, 64), 0.5))
    assert 0.4 < rbg.mean() < 0.6
    assert not np.asarray(dropout_keep_mask(key, (4, 8), 1.0)).any()
    assert np.asarray(dropout_keep_mask(key, (4, 8), 0.0)).all()


def test_training_loss_under_dropout_has_the_same_distribution_on_both_paths():
    # The model's own dropout sites (residuals, feed-forward, CVAE) on the packed mask give the
    # training loss the same mean and spread over rngs as flax's masks.
    cfg = ACTConfig(**{**STEP_CFG.__dict__, "dropout": 0.3})
    params = init_params(cfg, 0, (HW, HW))
    batch = _batch(1)
    loss_fn = make_loss_fn(cfg, 10.0, 0)
    keys = jax.random.split(jax.random.PRNGKey(11), 40)
    stats = {}
    for path in ("flax", "packed"):
        with speed_paths(dropout=path):
            f = jax.jit(lambda k: loss_fn(params, batch, k)[0])  # traced inside the context
            losses = np.array([float(f(k)) for k in keys])
        stats[path] = (losses.mean(), losses.std(ddof=1))
    (m0, s0), (m1, s1) = stats["flax"], stats["packed"]
    assert s0 > 0 and s1 > 0  # dropout does vary the loss
    se = np.sqrt((s0**2 + s1**2) / len(keys))
    assert abs(m0 - m1) < 4 * se, stats
    assert 0.5 < s1 / s0 < 2.0, stats


# ------------------------------------------------------------------------------ precision

def _dot_precisions(jaxpr):
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("dot_general", "conv_general_dilated"):
            out.append(eqn.params["precision"])
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (list, tuple)) else [v]):
                if isinstance(sub, (jax.extend.core.ClosedJaxpr, jax.extend.core.Jaxpr)):
                    out += _dot_precisions(getattr(sub, "jaxpr", sub))
    return out


def test_precision_names_mean_what_they_say():
    acts = {p: preset("quickstart", precision=p).act_config(3) for p in ("fp32", "tf32", "bf16")}
    assert (acts["fp32"].dtype, acts["fp32"].matmul_precision) == ("float32", "highest")
    assert (acts["tf32"].dtype, acts["tf32"].matmul_precision) == ("float32", "default")
    assert (acts["bf16"].dtype, acts["bf16"].matmul_precision) == ("bfloat16", "default")
    assert preset("paper").precision == "fp32"
    with pytest.raises(ValueError, match="matmul_precision"):
        ACTConfig(matmul_precision="fast")
    params = init_params(CFG, 0, (HW, HW))
    for prec, want in (("highest", jax.lax.Precision.HIGHEST), ("default", None)):
        cfg = ACTConfig(**{**CFG.__dict__, "matmul_precision": prec})
        loss_fn = make_loss_fn(cfg, 10.0, 0)
        grad = jax.make_jaxpr(jax.grad(lambda p: loss_fn(p, _batch(), jax.random.PRNGKey(0))[0]))
        precs = _dot_precisions(grad(params).jaxpr)
        assert len(precs) > 20  # forward and backward dots and convs
        expect = (want, want) if want is not None else None
        assert all(p == expect for p in precs), set(map(str, precs))


# ------------------------------------------------------------------------ FLOP counting

def test_flop_count_against_formulas():
    from jax import lax

    def conv(x, k):  # 3x3 SAME on 5x5: 13 (output, tap) pairs per dim read real inputs
        return lax.conv_general_dilated(x, k, (1, 1), "SAME",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC")).sum()

    x, k = jnp.ones((2, 5, 5, 3)), jnp.ones((3, 3, 3, 4))
    fwd = 2 * 2 * 4 * 3 * 13 * 13
    assert jaxpr_flops(jax.make_jaxpr(conv)(x, k)) == fwd
    # backward: the input and the kernel gradient, each as many multiply-adds as the forward
    assert jaxpr_flops(_dce(jax.make_jaxpr(jax.grad(conv, argnums=(0, 1)))(x, k))) == 2 * fwd

    def dense(a, w):
        return jnp.tanh(a @ w).sum()

    a, w = jnp.ones((6, 5)), jnp.ones((5, 7))
    assert jaxpr_flops(jax.make_jaxpr(dense)(a, w)) == 2 * 6 * 5 * 7
    assert jaxpr_flops(_dce(jax.make_jaxpr(jax.grad(dense, argnums=1))(a, w))) == 2 * 2 * 6 * 5 * 7
    # strided convs and their gradients count what XLA's cost analysis counts
    def strided(x, k):
        return lax.conv_general_dilated(x, k, (2, 2), ((3, 3), (3, 3)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC")).sum()

    xs, ks = jnp.ones((2, 16, 16, 3)), jnp.ones((7, 7, 3, 4))
    g = jax.grad(strided, argnums=(0, 1))
    xla = jax.jit(g).lower(xs, ks).cost_analysis()
    xla = xla[0] if isinstance(xla, (list, tuple)) else xla
    assert jaxpr_flops(_dce(jax.make_jaxpr(g)(xs, ks))) == pytest.approx(xla["flops"], rel=1e-3)


def test_train_throughput_variant_selection():
    """`--variant`: an exact name wins, a substring leaves the opt-in stride-16 variant out
    unless only it matches, a plain run times the presets only, a miss is refused."""
    names = lambda rows: [r[0] for r in rows]  # noqa: E731
    rows = variants(False, "all")
    assert names(select_variants(rows, None)) == ["paper-vit_s14-frozen", "paper-resnet18",
                                                  "sim-resnet18"]
    assert names(select_variants(rows, "resnet18")) == ["paper-resnet18", "sim-resnet18"]
    assert names(select_variants(rows, "sim-resnet18")) == ["sim-resnet18"]
    assert names(select_variants(rows, "s16")) == ["sim-s16-resnet18"]
    with pytest.raises(ValueError, match=r"--variant 'resnet50' matches none of \['paper-vit"):
        select_variants(rows, "resnet50")


@pytest.mark.parametrize("shape, window, strides", [
    ((2, 7, 7, 3), (3, 3), (2, 2)),       # odd: SAME pads one pixel high
    ((2, 8, 8, 3), (3, 3), (2, 2)),       # even
    ((1, 2, 5, 6, 4), (3, 3), (2, 2)),    # extra leading axes (cameras), non-square
    ((2, 6, 6, 2), (2, 2), (2, 2)),       # windows that do not overlap
    ((1, 5, 5, 2), (3, 3), (1, 1)),       # stride 1: a pixel in up to 9 windows
])
def test_max_pool_slices_path_equals_flax_values_and_gradient_ties_included(shape, window, strides):
    """Small integers make ties common (max-pool's gradient goes to the window's first maximum
    in row-major order) and keep every sum exact, so the two paths must agree bit for bit."""
    from jaxact.models import pooling

    r = np.random.default_rng(sum(shape))
    x = jnp.asarray(r.integers(-2, 3, shape).astype(np.float32))

    def pool(path, x):
        with speed_paths(max_pool=path):
            return pooling.max_pool(x, window, strides)

    ref = nn.max_pool(x, window, strides=strides, padding="SAME")
    np.testing.assert_array_equal(pool("reduce_window", x), ref)
    np.testing.assert_array_equal(pool("slices", x), ref)
    g = jnp.asarray(r.integers(-4, 5, ref.shape).astype(np.float32))
    grads = [jax.grad(lambda x: jnp.sum(pool(path, x) * g))(x) for path in ("reduce_window", "slices")]
    np.testing.assert_array_equal(grads[1], grads[0])
    assert float(jnp.abs(grads[0]).sum()) > 0
    vmapped = jax.vmap(lambda x: pool("slices", x))(x[None])[0]  # as inside a vmapped policy
    np.testing.assert_array_equal(vmapped, ref)


def test_max_pool_path_setting(monkeypatch):
    from jaxact.models import pooling

    assert layers.max_pool_path() == "reduce_window"
    monkeypatch.setenv("JAXACT_MAX_POOL", "slices")
    assert layers.max_pool_path() == "slices"
    with speed_paths(max_pool="reduce_window"):
        assert layers.max_pool_path() == "reduce_window"
    monkeypatch.setenv("JAXACT_MAX_POOL", "strided")
    with pytest.raises(ValueError, match=r"JAXACT_MAX_POOL='strided': expected one of"):
        pooling.max_pool(jnp.zeros((1, 4, 4, 1)), (3, 3), (2, 2))
    with pytest.raises(ValueError, match=r"speed_paths\(max_pool='fast'\)"):
        with speed_paths(max_pool="fast"):
            pass
