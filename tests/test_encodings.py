"""Encodings: equations against an independent numpy implementation, round trips, jit/vmap."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

import jaxact.encodings as encodings

RAILS = (0, 1)


def reference_numpy(name, state, state0, actions, rails):
    """The paper's equations, written element by element with numpy (independent of the lib)."""
    state, state0, actions = (np.array(a, np.float64) for a in (state, state0, actions))
    s_out, a_out = state.copy(), actions.copy()
    D = state.shape[-1]
    for d in range(D):
        if d not in rails:
            if name == "statefree":
                s_out[..., d] = 0.0
            continue
        if name == "eps":
            s_out[..., d] = state[..., d] - state0[..., d]
            a_out[..., d] = actions[..., d] - state0[..., None, d]
        elif name in ("chunk", "statefree"):
            s_out[..., d] = 0.0
            a_out[..., d] = actions[..., d] - state[..., None, d]
    return s_out, a_out


def test_names_lists_the_four_encodings():
    assert encodings.names() == ("abs", "eps", "chunk", "statefree")


@pytest.mark.parametrize("name", encodings.names())
@pytest.mark.parametrize("rails", [(0, 1), (1,), (0, 3, 9)])
def test_equations_match_independent_numpy(name, rails):
    rng = np.random.default_rng(0)
    B, H, D = 5, 7, 10
    state, state0 = rng.normal(size=(B, D)), rng.normal(size=(B, D))
    actions = rng.normal(size=(B, H, D))
    enc = encodings.get(name, rail_dims=rails)
    s_ref, a_ref = reference_numpy(name, state, state0, actions, rails)
    args = [jnp.asarray(a, jnp.float32) for a in (state, state0, actions)]
    np.testing.assert_allclose(enc.encode_state(args[0], args[1]), s_ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(
        enc.encode_actions(args[2], args[0], args[1]), a_ref, rtol=1e-6, atol=1e-6
    )


def test_paper_equations_on_a_hand_example():
    state0 = jnp.array([1.0, 2.0, 5.0])
    state = jnp.array([1.5, 2.5, 6.0])
    actions = jnp.array([[2.0, 3.0, 7.0], [3.0, 4.0, 8.0]])
    eps = encodings.get("eps", rail_dims=(0, 1))
    np.testing.assert_allclose(eps.encode_state(state, state0), [0.5, 0.5, 6.0])
    np.testing.assert_allclose(eps.encode_actions(actions, state, state0), [[1, 1, 7], [2, 2, 8]])
    chunk = encodings.get("chunk", rail_dims=(0, 1))
    np.testing.assert_allclose(chunk.encode_state(state, state0), [0.0, 0.0, 6.0])
    np.testing.assert_allclose(
        chunk.encode_actions(actions, state, state0), [[0.5, 0.5, 7], [1.5, 1.5, 8]]
    )
    free = encodings.get("statefree", rail_dims=(0, 1))
    np.testing.assert_allclose(free.encode_state(state, state0), [0.0, 0.0, 0.0])
    absolute = encodings.get("abs")
    np.testing.assert_allclose(absolute.encode_actions(actions, state, state0), actions)


@st.composite
def _episode_batch(draw):
    batch = draw(hnp.array_shapes(min_dims=0, max_dims=2, min_side=1, max_side=4))
    horizon = draw(st.integers(1, 12))
    dim = draw(st.integers(2, 12))
    floats = st.floats(-10.0, 10.0, width=32, allow_nan=False, allow_infinity=False)
    state = draw(hnp.arrays(np.float32, batch + (dim,), elements=floats))
    state0 = draw(hnp.arrays(np.float32, batch + (dim,), elements=floats))
    actions = draw(hnp.arrays(np.float32, batch + (horizon, dim), elements=floats))
    rails = draw(st.lists(st.integers(0, dim - 1), min_size=1, max_size=dim, unique=True))
    return state, state0, actions, tuple(rails)


@pytest.mark.parametrize("name", encodings.names())
@settings(max_examples=40, deadline=None)
@given(batch=_episode_batch())
def test_decode_inverts_encode(name, batch):
    state, state0, actions, rails = batch
    enc = encodings.get(name, rail_dims=rails)
    encoded = enc.encode_actions(actions, state, state0)
    decoded = enc.decode_actions(encoded, state, state0)
    # a - r + r is exact up to one rounding of the subtraction: |err| <= ulp(|a| + |r|).
    bound = 2 * np.finfo(np.float32).eps * (np.abs(actions) + 2 * np.abs(state).max() + 2 * np.abs(state0).max())
    assert np.all(np.abs(np.asarray(decoded) - actions) <= bound + 1e-30)
    # Non-rail dims are never touched: bit-exact.
    others = [d for d in range(state.shape[-1]) if d not in rails]
    np.testing.assert_array_equal(np.asarray(encoded)[..., others], actions[..., others])


@pytest.mark.parametrize("name", encodings.names())
def test_jit_and_vmap_match_eager(name):
    rng = np.random.default_rng(1)
    B, H, D = 6, 5, 10
    state, state0 = (jnp.asarray(rng.normal(size=(B, D)), jnp.float32) for _ in range(2))
    actions = jnp.asarray(rng.normal(size=(B, H, D)), jnp.float32)
    enc = encodings.get(name)
    eager = (enc.encode_state(state, state0), enc.encode_actions(actions, state, state0))
    jitted = jax.jit(lambda s, s0, a: (enc.encode_state(s, s0), enc.encode_actions(a, s, s0)))(
        state, state0, actions
    )
    vmapped = jax.vmap(lambda s, s0, a: (enc.encode_state(s, s0), enc.encode_actions(a, s, s0)))(
        state, state0, actions
    )
    for got in (jitted, vmapped):
        for x, y in zip(got, eager):
            np.testing.assert_array_equal(x, y)
    dec = jax.jit(enc.decode_actions)(eager[1], state, state0)
    np.testing.assert_allclose(dec, actions, atol=1e-6)


def test_encoding_is_hashable_static_argument():
    enc = encodings.get("eps")
    f = jax.jit(lambda e, s, s0: e.encode_state(s, s0), static_argnums=0)
    np.testing.assert_allclose(f(enc, jnp.ones(10), jnp.ones(10)), [0, 0] + [1] * 8)


def test_unknown_name_is_a_clear_error():
    with pytest.raises(ValueError, match=r"unknown encoding 'relative'.*abs.*eps.*chunk.*statefree"):
        encodings.get("relative")


def test_rail_dims_out_of_range():
    enc = encodings.get("eps", rail_dims=(0, 12))
    with pytest.raises(ValueError, match=r"rail dims \[12\] out of range for a 10-D state"):
        enc.encode_state(jnp.zeros(10), jnp.zeros(10))
    with pytest.raises(ValueError, match="non-negative"):
        encodings.get("eps", rail_dims=(-1,))
    with pytest.raises(ValueError, match="distinct"):
        encodings.get("eps", rail_dims=(0, 0))


def test_mismatched_shapes_are_clear_errors():
    enc = encodings.get("chunk")
    with pytest.raises(ValueError, match="same shape"):
        enc.encode_state(jnp.zeros((2, 10)), jnp.zeros((3, 10)))
    with pytest.raises(ValueError, match=r"actions must have shape \(..., H, D\)"):
        enc.encode_actions(jnp.zeros((2, 10)), jnp.zeros((2, 10)), jnp.zeros((2, 10)))
    with pytest.raises(ValueError, match="to match the state"):
        enc.encode_actions(jnp.zeros((2, 4, 9)), jnp.zeros((2, 10)), jnp.zeros((2, 10)))
    with pytest.raises(ValueError, match="to match the state"):
        enc.decode_actions(jnp.zeros((3, 4, 10)), jnp.zeros((2, 10)), jnp.zeros((2, 10)))
    with pytest.raises(ValueError, match="scalar"):
        enc.encode_state(jnp.zeros(()), jnp.zeros(()))


def test_zero_ft():
    ft = jnp.arange(18.0).reshape(3, 6)
    np.testing.assert_array_equal(encodings.zero_ft(ft, ft[0]), ft - ft[0])
    np.testing.assert_array_equal(encodings.zero_ft(ft, ft)[0], np.zeros(6))
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        encodings.zero_ft(jnp.zeros((3, 5)), jnp.zeros(5))
    with pytest.raises(ValueError, match="broadcasts"):
        encodings.zero_ft(jnp.zeros((3, 6)), jnp.zeros((2, 6)))


# ------------------------------------------------ what each encoding feeds of the F/T (issue 18)
@pytest.mark.parametrize("name", encodings.names())
def test_every_encoding_but_statefree_feeds_the_zeroed_ft(name):
    """abs / eps / chunk feed ft - ft0 (the paper's 0/Chunk keeps the F/T the robot always
    has); statefree feeds zeros, for any F/T, with the shapes still checked."""
    rng = np.random.default_rng(3)
    ft, ft0 = rng.normal(size=(4, 6)).astype(np.float32), rng.normal(size=6).astype(np.float32)
    enc = encodings.get(name)
    for xp in (np, jnp):
        got = np.asarray(enc.encode_ft(xp.asarray(ft), xp.asarray(ft0), xp))
        want = np.zeros_like(ft) if name == "statefree" else ft - ft0
        np.testing.assert_array_equal(got, want)
        assert got.shape == (4, 6)
    assert enc.ft_input == (name != "statefree")
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        enc.encode_ft(np.zeros((3, 5)), np.zeros(5), np)


def _chain(name, rng):
    """A Chain of `name` over random data, with statistics of its own encoded inputs (what the
    batch pipeline computes), in numpy."""
    from jaxact import normalize, transforms
    from jaxact.spec import GHOST

    state0 = rng.normal(size=(50, 10))
    state = state0 + rng.normal(0, 0.1, (50, 10))
    ft0, ft = rng.normal(size=(50, 6)), rng.normal(size=(50, 6)) * 3
    enc = encodings.get(name, GHOST.rail_dims)
    acts = enc.encode_actions(state[:, None] + rng.normal(size=(50, 4, 10)), state, state0, np)
    stats = {"state": normalize.compute(enc.encode_state(state, state0, np)),
             "ft": normalize.compute(enc.encode_ft(ft, ft0, np)),
             "action": normalize.compute(acts)}
    return transforms.Chain.make(GHOST, name, "mean_std", stats)


@pytest.mark.parametrize("mode", ["mean_std", "min_max", "quantile"])
def test_statefree_policy_inputs_are_all_zero_for_any_episode_and_chunk_keeps_the_ft(mode):
    """What the network sees (Chain.model_state ++ model_ft, the JAX and the numpy policy's
    inputs): statefree, all zeros whatever the episode (also with statistics of another
    encoding, e.g. a checkpoint's); chunk, its rails zero and the normalized F/T."""
    import dataclasses

    from jaxact import normalize

    rng = np.random.default_rng(11)
    free = _chain("statefree", rng)
    chunk = dataclasses.replace(_chain("chunk", rng), norm_mode=mode)
    foreign = dataclasses.replace(free, stats=chunk.stats, norm_mode=mode)
    for _ in range(5):  # episodes: random starts, random F/T offsets and readings
        s0, ft0 = np.broadcast_to(rng.normal(size=10) * 2, (7, 10)), rng.normal(size=6) * 5
        s, ft = s0 + rng.normal(size=(7, 10)), ft0 + rng.normal(size=(7, 6)) * 5
        for chain in (free, foreign):
            for xp in (np, jnp):
                x = np.concatenate([np.asarray(chain.model_state(s, s0, xp)),
                                    np.asarray(chain.model_ft(ft, ft0, xp))], -1)
                assert x.shape == (7, 16) and np.all(x == 0), x
        got = np.asarray(chunk.model_ft(ft, ft0, np))
        want = normalize.normalize(ft - ft0, chunk.stats["ft"], mode, np)
        np.testing.assert_allclose(got, want, rtol=1e-6)
        assert np.ptp(got, axis=0).min() > 0  # the reading moves the input
        np.testing.assert_array_equal(np.asarray(chunk.model_state(s, s0, np))[:, :2],
                                      np.zeros((7, 2)))


def test_checkpoints_of_a_changed_meaning_are_refused():
    """statefree's meaning changed at checkpoint schema 3 (it fed the F/T before); the other
    encodings mean what they meant at schema 2."""
    for name in encodings.names():
        encodings.check_meaning(name, 3, "x")
        if name != "statefree":
            encodings.check_meaning(name, 2, "x")
    with pytest.raises(ValueError, match=r"run/7: a policy of encoding 'statefree' from "
                                         r"checkpoint schema 2: .*trained on the F/T"):
        encodings.check_meaning("statefree", 2, "run/7")


@pytest.mark.parametrize("name", encodings.names())
def test_non_rail_dims_pass_through_bit_for_bit_even_subnormals(name):
    # XLA flushes subnormals to zero in arithmetic; the encodings select, so they survive.
    tiny = np.float32(1e-45)
    state = jnp.full((3,), tiny)
    actions = jnp.full((1, 3), tiny)
    enc = encodings.get(name, rail_dims=(0,))
    out = np.asarray(enc.encode_actions(actions, state, state))
    np.testing.assert_array_equal(out[:, 1:], np.asarray(actions)[:, 1:])
    back = np.asarray(enc.decode_actions(out, state, state))
    np.testing.assert_array_equal(back[:, 1:], np.asarray(actions)[:, 1:])
    if name in ("abs", "eps"):
        np.testing.assert_array_equal(np.asarray(enc.encode_state(state, state))[1:], np.asarray(state)[1:])


# ------------------------------------------- the real bound of decode(encode(a)) (issue 18)
U32 = 2.0 ** -24  # float32 unit roundoff: fl(x) = x (1 + d), |d| <= u


@pytest.mark.parametrize("name", ["eps", "chunk", "statefree"])
def test_decode_error_is_two_roundings_and_zero_where_sterbenz_applies(name):
    """decode(encode(a)) computes fl(fl(a - r) + r) in float32 (r: the rail reference, s_0 or
    s_t). With d = fl(a - r) = (a - r)(1 + d1) and fl(d + r) = (d + r)(1 + d2), |di| <= u:
        error = (a - r) d1 + (a + (a - r) d1) d2,   |error| <= (2u + u^2)(|a| + |r|).
    It is exactly zero when a and r are within a factor 2 of each other (Sterbenz: a - r is then
    exact, and d + r = a is representable). Values: rail positions over the sim's ranges (X
    -0.25..3.85 m, Z 0..2 m) with targets near and far from the reference, crossing zero."""
    rng = np.random.default_rng(7)
    n, horizon = 4000, 8
    lo, hi = np.array([-0.25, 0.0]), np.array([3.85, 2.0])
    state0 = np.zeros((n, 10), np.float32)
    state0[:, :2] = rng.uniform(lo, hi, (n, 2))
    state = state0.copy()
    state[:, :2] += rng.normal(0, 0.05, (n, 2))  # a few cm from the episode's start
    actions = np.repeat(state[:, None], horizon, 1)
    actions[..., :2] += rng.normal(0, 0.02, (n, horizon, 2)) * rng.choice([1, 30], (n, horizon, 1))
    actions = actions.astype(np.float32)
    state, state0 = state.astype(np.float32), state0.astype(np.float32)
    enc = encodings.get(name, RAILS)
    decoded = np.asarray(enc.decode_actions(enc.encode_actions(actions, state, state0, xp=np),
                                            state, state0, xp=np))
    a = actions[..., :2].astype(np.float64)
    r = np.broadcast_to(np.asarray(enc.reference(state, state0, xp=np))[:, None, :2], a.shape)
    r = r.astype(np.float64)
    err = np.abs(decoded[..., :2].astype(np.float64) - a)
    bound = (2 * U32 + U32**2) * (np.abs(a) + np.abs(r))
    assert np.all(err <= bound), float((err / bound).max())
    sterbenz = (a * r > 0) & (np.abs(r) / 2 <= np.abs(a)) & (np.abs(a) <= 2 * np.abs(r))
    assert np.all(err[sterbenz] == 0)
    # The inverse is not exact in general: some entries are off, by up to the bound's order.
    assert (err > 0).any() and float((err / bound).max()) > 0.1
    # The non-rail components are untouched, bit for bit.
    np.testing.assert_array_equal(decoded[..., 2:], actions[..., 2:])
    # The same through jax.numpy (XLA on the CPU keeps float32 rounding: no reassociation).
    dec_j = np.asarray(enc.decode_actions(enc.encode_actions(jnp.asarray(actions), state, state0),
                                          state, state0))
    np.testing.assert_array_equal(dec_j, decoded)


# ----------------------------------- the traced encoding (one compiled program for all four)

def test_a_traced_encoding_equals_its_static_one_bit_for_bit_in_one_compiled_function():
    """`TracedEncoding(flag_arrays())` inside jit gives what the static encoding gives in numpy,
    bit for bit — signed zeros and subnormals included (selects, not arithmetic) — and the four
    encodings run through ONE compiled function: the flags are arguments, not constants."""
    rng = np.random.default_rng(3)
    state, state0 = (rng.standard_normal((4, 10)).astype(np.float32) for _ in range(2))
    actions = rng.standard_normal((4, 5, 10)).astype(np.float32)
    ft, ft0 = (rng.standard_normal((4, 6)).astype(np.float32) for _ in range(2))
    state[0], state0[1], actions[2], actions[3, :, 5:] = -0.0, -0.0, -0.0, 1e-45

    @jax.jit
    def traced(flags, state, state0, actions, ft, ft0):
        enc = encodings.TracedEncoding(RAILS, flags)
        return (enc.encode_state(state, state0), enc.encode_actions(actions, state, state0),
                enc.decode_actions(actions, state, state0), enc.encode_ft(ft, ft0),
                enc.reference(state, state0))

    for name in encodings.names():
        enc = encodings.get(name, RAILS)
        got = traced(enc.flag_arrays(), state, state0, actions, ft, ft0)
        want = (enc.encode_state(state, state0, np), enc.encode_actions(actions, state, state0, np),
                enc.decode_actions(actions, state, state0, np), enc.encode_ft(ft, ft0, np),
                enc.reference(state, state0, np))
        for what, g, w in zip(("state", "actions", "decoded", "ft", "reference"), got, want):
            assert np.asarray(g).dtype == w.dtype, (name, what)
            np.testing.assert_array_equal(np.asarray(g).view(np.uint32), w.view(np.uint32),
                                          err_msg=f"{name} {what}")
    assert traced._cache_size() == 1


def test_a_traced_encoding_names_missing_flags_and_has_no_metadata():
    flags = encodings.get("eps").flag_arrays()
    del flags["ft_input"]
    with pytest.raises(ValueError, match=r"flags lack \['ft_input'\]"):
        encodings.TracedEncoding(RAILS, flags)
    from jaxact import transforms
    from jaxact.spec import GHOST
    chain = transforms.Chain(GHOST, encodings.TracedEncoding(RAILS, encodings.get("eps").flag_arrays()))
    with pytest.raises(ValueError, match="traced"):
        chain.to_meta()
