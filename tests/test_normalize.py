"""Normalization statistics over encoded data; (un)normalize; JSON round trip."""

import json

import numpy as np
import pytest
import jax
import jax.numpy as jnp
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

import jaxact.encodings as encodings
import jaxact.normalize as normalize


def test_stats_match_numpy_formulas():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 4))
    s = normalize.compute(x)
    np.testing.assert_allclose(s.mean, x.mean(0))
    np.testing.assert_allclose(s.std, np.sqrt(((x - x.mean(0)) ** 2).mean(0)))
    np.testing.assert_allclose(s.min, x.min(0))
    np.testing.assert_allclose(s.max, x.max(0))
    srt = np.sort(x, 0)
    # Linear interpolation between order statistics at position q * (n - 1).
    pos = 0.01 * 999
    lo = srt[int(pos)] + (pos - int(pos)) * (srt[int(pos) + 1] - srt[int(pos)])
    np.testing.assert_allclose(s.q01, lo)
    assert s.count == 1000


def test_mask_excludes_padded_chunk_steps():
    actions = np.zeros((2, 3, 2))
    actions[:, :2] = 1.0
    actions[:, 2] = 1e6  # padding that must not leak into the statistics
    mask = np.array([[True, True, False]] * 2)
    s = normalize.compute(actions, mask=mask)
    np.testing.assert_allclose(s.max, [1.0, 1.0])
    assert s.count == 4


def test_statistics_are_computed_after_encoding():
    # Two episodes at very different rail starts: absolute X has a large spread,
    # episode-relative X none — the stats must see the encoded values.
    state = np.array([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [5.0, 0.0]], np.float32)
    state0 = state.copy()
    enc = encodings.get("eps", rail_dims=(0,))
    s_abs = normalize.compute(state)
    s_eps = normalize.compute(np.asarray(enc.encode_state(state, state0)))
    assert s_abs.std[0] == pytest.approx(2.5)
    assert s_eps.std[0] == 0.0


@pytest.mark.parametrize("mode", normalize.MODES)
def test_normalize_round_trip_and_target_range(mode):
    rng = np.random.default_rng(1)
    x = rng.uniform(-3, 7, size=(500, 5)).astype(np.float32)
    x[:, 4] = 2.0  # a constant dim: the floor keeps it finite
    s = normalize.compute(x)
    y = normalize.normalize(x, s, mode)
    assert np.all(np.isfinite(y))
    if mode == "min_max":
        np.testing.assert_allclose(np.min(y[:, :4], 0), -1, atol=1e-5)
        np.testing.assert_allclose(np.max(y[:, :4], 0), 1, atol=1e-5)
    if mode == "mean_std":
        np.testing.assert_allclose(np.mean(y[:, :4], 0), 0, atol=1e-4)
        np.testing.assert_allclose(np.std(y[:, :4], 0), 1, atol=1e-4)
    np.testing.assert_allclose(y[:, 4], 0.0, atol=1e-6)
    np.testing.assert_allclose(normalize.unnormalize(y, s, mode), x, rtol=1e-5, atol=1e-5)
    # Same definitions through numpy (the robot-side policy uses xp=numpy).
    y_np = normalize.normalize(x, s, mode, xp=np)
    assert isinstance(y_np, np.ndarray)
    np.testing.assert_allclose(y_np, y, rtol=1e-6, atol=1e-6)


def test_normalize_is_jittable():
    x = jnp.arange(12.0).reshape(4, 3)
    s = normalize.compute(np.asarray(x))
    np.testing.assert_allclose(
        jax.jit(lambda v: normalize.normalize(v, s))(x), normalize.normalize(x, s)
    )


@settings(max_examples=30, deadline=None)
@given(
    hnp.arrays(
        np.float64,
        hnp.array_shapes(min_dims=2, max_dims=3, min_side=1, max_side=6),
        elements=st.floats(-1e6, 1e6, allow_nan=False),
    )
)
def test_stats_json_round_trip_is_lossless(x):
    s = {"state": normalize.compute(x), "action": normalize.compute(x * 3.1, floor=1e-3)}
    back = normalize.from_json(normalize.to_json(s))
    assert back.keys() == s.keys()
    for k in s:
        assert back[k] == s[k]


def test_errors():
    with pytest.raises(ValueError, match="non-finite"):
        normalize.compute(np.array([[1.0, np.nan]]))
    with pytest.raises(ValueError, match="at least one"):
        normalize.compute(np.zeros((2, 3)), mask=np.zeros(2, bool))
    with pytest.raises(ValueError, match="mask shape"):
        normalize.compute(np.zeros((2, 3)), mask=np.zeros(3, bool))
    with pytest.raises(ValueError, match=r"\(\.\.\., D\)"):
        normalize.compute(np.zeros(()))
    s = normalize.compute(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="unknown normalization mode 'zscore'"):
        normalize.normalize(np.zeros((2, 3)), s, "zscore")
    with pytest.raises(ValueError, match="does not match 3-D"):
        normalize.normalize(np.zeros((2, 4)), s)
    with pytest.raises(ValueError, match="not valid JSON"):
        normalize.from_json("{")
    bad = json.loads(normalize.to_json({"state": s}))
    del bad["state"]["q99"]
    with pytest.raises(ValueError, match=r"\['state'\].*missing keys \['q99'\]"):
        normalize.from_json(json.dumps(bad))
    with pytest.raises(ValueError, match="floor must be positive"):
        normalize.compute(np.zeros((4, 3)), floor=0.0)
