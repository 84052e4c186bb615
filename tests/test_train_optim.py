"""Optimiser pieces of jaxact.train: the paper's schedule, AdamW equivalence, frozen backbone,
and the CLI config."""

import math

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxact.config import PRESETS, TrainConfig, build_parser, parse_args, preset
from jaxact.train import lr_schedule, lr_values, make_optimizer


def _formula(t, peak=1e-4, end=1e-5, warmup=1000, decay=150000):
    if t < warmup:
        return peak * t / warmup
    return end + (peak - end) * 0.5 * (1 + math.cos(math.pi * min(t - warmup, decay) / decay))


STEPS = [0, 1, 500, 999, 1000, 1001, 20000, 76000, 150999, 151000, 151001, 200000]


def test_paper_schedule_matches_the_formula():
    cfg = preset("paper")
    sched = lr_schedule(cfg)
    for t in STEPS:
        np.testing.assert_allclose(float(sched(t)), _formula(t), rtol=1e-5, atol=1e-12)
    assert float(sched(1000)) == pytest.approx(1e-4)
    assert float(sched(151000)) == pytest.approx(1e-5)
    assert float(sched(200000)) == pytest.approx(1e-5)
    # optax's one-call version counts the warm-up inside decay_steps: same curve with W + D.
    ref = optax.warmup_cosine_decay_schedule(0.0, 1e-4, 1000, 1000 + 150000, 1e-5)
    for t in STEPS:
        np.testing.assert_allclose(float(sched(t)), float(ref(t)), rtol=1e-5, atol=1e-12)


def test_schedule_without_warmup():
    cfg = TrainConfig(warmup=0, decay_steps=100, lr=1e-3, lr_end=1e-4)
    assert preset("sim").lr == 1e-4 and preset("paper").warmup == 1000
    for t in (0, 50, 100, 300):
        np.testing.assert_allclose(float(lr_schedule(cfg)(t)),
                                   _formula(t, 1e-3, 1e-4, 0, 100), rtol=1e-5)



def test_the_loops_lr_table_is_the_schedule():
    # The loop reads each step's lr from a table computed once (not the schedule per step):
    # the same curve as the closed form, and as the schedule evaluated alone.
    cfg = TrainConfig(warmup=100, decay_steps=900, lr=2e-4, lr_end=2e-5, steps=1200)
    table = lr_values(lr_schedule(cfg), cfg.steps)
    assert table.shape == (1200,) and table.dtype == np.float32
    for t in (0, 1, 50, 99, 100, 101, 550, 999, 1000, 1001, 1199):
        np.testing.assert_allclose(table[t], _formula(t, 2e-4, 2e-5, 100, 900), rtol=1e-5)
        np.testing.assert_allclose(table[t], float(lr_schedule(cfg)(t)), rtol=5e-6, atol=0)
    assert lr_values(lr_schedule(cfg), 0).shape == (0,)


def _tree(seed):
    r = np.random.default_rng(seed)
    return {"backbone": {"w": jnp.asarray(r.standard_normal((3, 4)), jnp.float32)},
            "head": {"w": jnp.asarray(r.standard_normal((4, 2)), jnp.float32),
                     "b": jnp.asarray(r.standard_normal((2,)), jnp.float32)}}


def test_update_with_external_lr_is_optax_adamw():
    # The train step multiplies the transform's output by -lr (so lr can be an argument of one
    # compiled step); that must be exactly optax.adamw.
    params = _tree(0)
    ours = make_optimizer(0.0, 1e-2, False, params)
    ref = optax.adamw(lambda t: 1e-3 * (t + 1), b1=0.9, b2=0.999, eps=1e-8, weight_decay=1e-2)
    s_ours, s_ref = ours.init(params), ref.init(params)
    p_ours = p_ref = params
    for t in range(3):
        g = _tree(10 + t)
        u, s_ours = ours.update(g, s_ours, p_ours)
        p_ours = optax.apply_updates(p_ours, jax.tree_util.tree_map(lambda x: -1e-3 * (t + 1) * x, u))
        u, s_ref = ref.update(g, s_ref, p_ref)
        p_ref = optax.apply_updates(p_ref, u)
    for a, b in zip(jax.tree_util.tree_leaves(p_ours), jax.tree_util.tree_leaves(p_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_frozen_backbone_gets_no_update_not_even_weight_decay():
    params = _tree(0)
    tx = make_optimizer(1.0, 0.1, True, params)
    state = tx.init(params)
    u, _ = tx.update(_tree(1), state, params)
    np.testing.assert_array_equal(u["backbone"]["w"], 0.0)
    assert float(jnp.abs(u["head"]["w"]).max()) > 0


def test_cli_presets_and_overrides():
    cfg = parse_args(["--preset", "paper", "--steps", "7", "--no-freeze-backbone",
                      "--precision", "bf16"])
    assert (cfg.steps, cfg.freeze_backbone, cfg.precision) == (7, False, "bf16")
    assert (cfg.hidden, cfg.ff, cfg.heads, cfg.enc_layers, cfg.dec_layers, cfg.chunk) == (
        512, 3200, 8, 4, 9, 100)
    assert cfg.backbone == "vit_s14" and cfg.batch_size == 1024
    assert parse_args([]) == TrainConfig()
    assert set(PRESETS) == {"quickstart", "sim", "paper"}
    help_text = build_parser().format_help()
    for flag in ("--preset", "--encoding", "--dataset", "--steps", "--batch-size", "--out",
                 "--resume", "--precision", "--seed", "--hidden", "--ff", "--heads",
                 "--enc-layers", "--dec-layers", "--latent", "--chunk", "--backbone",
                 "--image-size", "--lr", "--warmup", "--decay-steps", "--kl-weight",
                 "--ckpt-every", "--ckpt-keep", "--log-every", "--cache-backbone-features"):
        assert flag in help_text
    with pytest.raises(SystemExit):
        parse_args(["--encoding", "nope"])
    with pytest.raises(ValueError, match="cache-backbone-features needs --freeze-backbone"):
        parse_args(["--cache-backbone-features"])
    d = cfg.to_dict()
    assert TrainConfig.from_dict(d) == cfg
