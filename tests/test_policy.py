"""jaxact.transforms + jaxact.execution + jaxact.policy: a checkpoint acts exactly as it was
trained. Real training runs (2 steps, tiny), real Orbax checkpoints, the real simulator."""

import dataclasses

import jaxact  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import jaxact.datasets as jd
from jaxact import encodings, execution, policy as policy_lib, transforms
from jaxact.models.act import ACT
from jaxact.spec import GHOST

ENCODINGS = encodings.names()


def _pipeline(ds, encoding, stats=None, batch_size=6, chunk=8):
    return jd.BatchPipeline(ds, encoding=encoding, chunk=chunk, batch_size=batch_size,
                            stats=stats, seed=3, threads=0)


def _obs(host, i, state_key="state", ft_key="ft"):
    return {"state": host[state_key][i], "ft": host[ft_key][i],
            "images": {c: host["images"][i, k] for k, c in enumerate(GHOST.cameras)}}


# --------------------------------------------------------------------------------- the chain

@pytest.mark.parametrize("encoding", ENCODINGS)
def test_chain_inverse_undoes_the_forward_on_recorded_data(train_dataset, encoding):
    ds = jd.open_dataset(train_dataset)
    pipe = _pipeline(ds, encoding, batch_size=32)
    h = pipe.host_batch(0)
    a, s, s0 = h["actions"], h["state"], h["state0"]
    for xp in (np, jnp):
        back = np.asarray(pipe.chain.decode_actions(pipe.chain.model_targets(a, s, s0, xp), s, s0, xp))
        # float32: (a - r - offset) / scale * scale + offset + r rounds at most a few ulp of
        # the magnitudes involved
        bound = 8 * np.finfo(np.float32).eps * (np.abs(a) + np.abs(s)[:, None] + 1.0)
        assert np.all(np.abs(back - a) <= bound), float(np.max(np.abs(back - a)))


def test_resize_matches_jax_image_resize():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, 37, 50, 3), dtype=np.uint8)
    for size in ((16, 20), (37, 50), (64, 80)):
        want = jax.image.resize(jnp.asarray(img, jnp.float32), (2, *size, 3), "bilinear")
        rows = transforms.resize_matrix(37, size[0])
        cols = transforms.resize_matrix(50, size[1])
        got = np.einsum("hH,wW,bHWc->bhwc", rows, cols, img.astype(np.float64))
        np.testing.assert_allclose(got, np.asarray(want), atol=2e-3)
        out_np = transforms.resize_images(img, size, np)
        out_j = np.asarray(transforms.resize_images(jnp.asarray(img), size, jnp))
        assert out_np.dtype == np.uint8 and out_np.shape == (2, *size, 3)
        # numpy and XLA sum in different orders: rounding may flip on exact .5 ties only
        assert np.abs(out_np.astype(int) - out_j).max() <= 1
        assert np.mean(out_np != out_j) < 1e-3


# ---------------------------------------------------------------------- ensembling / chunks

def _original_act_ensemble(chunks, m):
    """tonyzhaozh/act's temporal ensembling, written from its description: a (T, T + H, D)
    buffer of every prediction, weights exp(-m i) over the populated rows, i = 0 oldest."""
    t_max, h, d = chunks.shape
    buf = np.zeros((t_max, t_max + h, d))
    filled = np.zeros((t_max, t_max + h), bool)
    out = []
    for t in range(t_max):
        buf[t, t:t + h] = chunks[t]
        filled[t, t:t + h] = True
        rows = buf[filled[:, t], t]
        w = np.exp(-m * np.arange(len(rows)))
        out.append((w[:, None] * rows).sum(0) / w.sum())
    return np.asarray(out)


OPEN = {"lower": np.full(10, -1e6, np.float32), "upper": np.full(10, 1e6, np.float32),
        "max_delta": np.full(10, 1e6, np.float32)}


@pytest.mark.parametrize("m", [0.01, 0.3])
@pytest.mark.parametrize("encoding", ["abs", "eps", "chunk"])
def test_ensembling_matches_the_original_buffer(train_dataset, encoding, m):
    """Each chunk is decoded with the reference of the step it was predicted at, then ensembled;
    the O(H*D) ring equals the original (T, T+H, D) buffer."""
    ds = jd.open_dataset(train_dataset)
    chain = _pipeline(ds, encoding).chain
    rng = np.random.default_rng(1)
    t_max, h = 30, 8
    states = rng.normal(size=(t_max, 10)).astype(np.float32)
    preds = rng.normal(size=(t_max, h, 10)).astype(np.float32)
    s0 = states[0]
    decoded = np.stack([chain.decode_actions(preds[t], states[t], s0, np) for t in range(t_max)])
    want = _original_act_ensemble(decoded.astype(np.float64), m)
    mode = execution.ExecMode("ensemble", 1, m)
    for xp in (np, jnp):
        carry = execution.init_carry(s0, np.zeros(6), h, xp)
        got = []
        for t in range(t_max):
            assert bool(execution.needs_query(carry, mode, xp))
            carry = execution.absorb(carry, decoded[t], mode, xp)
            carry, target = execution.emit(carry, states[t], OPEN, mode, xp)
            got.append(np.asarray(target))
        np.testing.assert_allclose(np.asarray(got), want, rtol=2e-5, atol=2e-5)


def test_chunk_k_runs_k_actions_open_loop_then_requeries():
    rng = np.random.default_rng(2)
    h, k = 8, 3
    mode = execution.ExecMode.parse("chunk:3", chunk=h)
    carry = execution.init_carry(np.zeros(10), np.zeros(6), h, np)
    queries, got, want = 0, [], []
    for t in range(10):
        if execution.needs_query(carry, mode, np):
            chunk = rng.normal(size=(h, 10)).astype(np.float32)
            carry = execution.absorb(carry, chunk, mode, np)
            queries, q = queries + 1, t
        carry, target = execution.emit(carry, np.zeros(10), OPEN, mode, np)
        got.append(target)
        want.append(chunk[t - q])
        assert t - q < k
    assert queries == 4  # t = 0, 3, 6, 9
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    with pytest.raises(ValueError, match="K must be in"):
        execution.ExecMode.parse("chunk:9", chunk=h)
    with pytest.raises(ValueError, match="expected 'ensemble' or 'chunk:K'"):
        execution.ExecMode.parse("temporal")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10, 10, width=32), min_size=3, max_size=3),
       st.lists(st.floats(-10, 10, width=32), min_size=3, max_size=3),
       st.lists(st.floats(-5, 5, width=32), min_size=6, max_size=6),
       st.lists(st.floats(0.0625, 3, width=32), min_size=3, max_size=3))
def test_envelope_never_lets_a_target_past_a_limit(target, state, bounds, max_delta):
    """Limits and distance hold; a clamp is counted only where it moved the target noticeably
    (an overshoot of a limit by a hair is clamped but not counted)."""
    lo = np.minimum(bounds[:3], bounds[3:])
    hi = np.maximum(bounds[:3], bounds[3:])
    env = execution.Envelope(lo, hi, max_delta)
    target, state = np.float32(target), np.float32(state)
    out, clamped = env.clamp(target, state, np)
    assert np.all(out >= env.lower) and np.all(out <= env.upper)
    inside = (state >= env.lower) & (state <= env.upper)
    # within the limits, never further from the measured state than max_delta
    assert np.all(np.abs(out - state)[inside] <= env.max_delta[inside] * (1 + 1e-6) + 1e-6)
    # counted where the envelope moved the target by more than 5% of the joint's distance
    moved = np.abs(out.astype(np.float64) - target)
    assert np.all(clamped <= (out != target))
    assert np.all(clamped[moved > 0.051 * env.max_delta])
    assert not np.any(clamped[moved < 0.049 * env.max_delta])
    # a target already inside the envelope passes unchanged
    ok = (target >= np.maximum(lo, state - env.max_delta)) & (target <= np.minimum(hi, state + env.max_delta))
    assert np.array_equal(out[ok], target[ok])


# -------------------------------------------------------------------------------- the policy

@pytest.fixture(scope="module")
def eps_policy(tiny_checkpoint):
    return policy_lib.load(tiny_checkpoint("eps"))


def test_policy_sees_what_training_saw_and_predicts_what_it_trains(eps_policy, train_dataset):
    """Fed the batch pipeline's own samples, the policy builds the model inputs the pipeline
    builds and its network output equals the model output the loss was computed on."""
    pol = eps_policy
    ds = jd.open_dataset(train_dataset)
    pipe = _pipeline(ds, "eps", stats=pol.meta["data"]["stats"])
    host, dev = pipe.host_batch(0), pipe.batch(0)
    pred_train, _, _ = ACT(pol.core.act_cfg).apply(
        {"params": pol.params["model"]}, {k: dev[k] for k in ("images", "state", "ft")}, train=False)
    core = pol.core
    model_inputs = jax.jit(core.model_inputs)  # as inside the policy's jitted step
    for i in range(pipe.batch_size):
        carry = core.init(_obs(host, i, "state0", "ft0"))
        inputs = model_inputs(pol.params, carry, _obs(host, i))
        # XLA's CPU backend divides vectorised rows with a refined reciprocal, not IEEE
        # division: a (B, D) batch and one (D,) row can differ by 1 ulp (numpy agrees with
        # the row). The same definitions run; only the hardware rounding differs.
        ulp = np.finfo(np.float32).eps
        np.testing.assert_allclose(np.asarray(inputs["state"]), np.asarray(dev["state"][i]),
                                   rtol=2 * ulp, atol=2 * ulp)
        np.testing.assert_allclose(np.asarray(inputs["ft"]), np.asarray(dev["ft"][i]),
                                   rtol=2 * ulp, atol=2 * ulp)
        np.testing.assert_array_equal(np.asarray(inputs["images"]), host["images"][i])
        pred = core.forward(pol.params["model"], inputs)
        np.testing.assert_allclose(np.asarray(pred), np.asarray(pred_train[i]), atol=1e-5)


def _episode_obs(ds, ep=0, steps=6):
    e = ds.episode(ep)
    return [{"state": e["state"][t], "ft": e["ft"][t],
             "images": {c: e["images"][c][t] for c in GHOST.cameras}} for t in range(steps)]


def _shift_rails(obs, delta):
    s = obs["state"].copy()
    s[list(GHOST.rail_dims)] += delta
    return {**obs, "state": s}


def _rollout_targets(pol, params, observations):
    core = pol.core
    carry = core.init(observations[0])
    out = []
    for obs in observations:
        carry, target = core.step(params, carry, obs)
        out.append(np.asarray(target))
    return np.asarray(out)


@pytest.mark.parametrize("encoding", ["eps", "chunk", "statefree", "abs"])
def test_rail_offset_equivariance(tiny_checkpoint, train_dataset, encoding):
    """eps/chunk/statefree: shifting every observed rail state by delta shifts the targets by
    delta on the rails and leaves the other joints equal; abs is not equivariant."""
    pol = policy_lib.load(tiny_checkpoint(encoding))
    params = {**pol.params, "envelope": {k: jnp.asarray(v) for k, v in OPEN.items()}}
    ds = jd.open_dataset(train_dataset)
    observations = _episode_obs(ds)
    delta = np.array([0.37, -0.21], np.float32)
    base = _rollout_targets(pol, params, observations)
    shifted = _rollout_targets(pol, params, [_shift_rails(o, delta) for o in observations])
    rails, rest = list(GHOST.rail_dims), [i for i in range(10) if i not in GHOST.rail_dims]
    if encoding == "abs":
        assert not np.allclose(shifted[:, rails] - base[:, rails], delta, atol=1e-4)
        return
    np.testing.assert_allclose(shifted[:, rails] - base[:, rails], np.broadcast_to(delta, (6, 2)),
                               atol=2e-6)
    np.testing.assert_allclose(shifted[:, rest], base[:, rest], atol=1e-6)


def test_every_encoding_shares_one_compiled_policy_and_decodes_as_its_named_chain(
        tiny_checkpoint, train_dataset):
    """Checkpoints of the four encodings (one configuration) have equal static cores, so one
    jitted predict serves them all (the encoding is a traced argument: its flags); each
    prediction equals the one built from the checkpoint's named chain (static encoding, the
    definitions the numpy policy and the training pipeline run)."""
    pols = [policy_lib.load(tiny_checkpoint(e)) for e in ("eps", "abs", "chunk", "statefree")]
    assert len({p.core for p in pols}) == 1
    predict = jax.jit(pols[0].core.predict)
    forward = jax.jit(pols[0].core.forward)
    ds = jd.open_dataset(train_dataset)
    first, obs = _episode_obs(ds, ep=2, steps=5)[::4]
    obs = _shift_rails(obs, np.array([0.05, -0.03], np.float32))  # a rail state unlike s0
    preds = []
    for pol in pols:
        carry = pol.core.init(first)
        got = np.asarray(predict(pol.params, carry, obs))
        chain, s, s0 = pol.chain, jnp.asarray(obs["state"]), carry["s0"]
        inputs = {"state": chain.model_state(s, s0, jnp),
                  "ft": chain.model_ft(jnp.asarray(obs["ft"]), carry["ft0"], jnp),
                  "images": chain.model_images(jnp.stack([obs["images"][c] for c in GHOST.cameras]),
                                               jnp)}
        want = np.asarray(chain.decode_actions(forward(pol.params["model"], inputs), s, s0, jnp))
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6, err_msg=pol.encoding)
        preds.append(got)
    assert predict._cache_size() == 1
    for a, b in zip(preds, preds[1:]):
        assert not np.allclose(a, b, atol=1e-4)
    with pytest.raises(ValueError, match=r"params\['encoding'\] .* are not the flags of the "
                                         r"metadata's encoding 'abs'"):
        policy_lib.Policy(pols[1].core, {**pols[1].params, "encoding": pols[0].params["encoding"]},
                          pols[1].meta)


def _with_ft(observations, ft):
    return [{**o, "ft": f} for o, f in zip(observations, ft)]


@pytest.mark.parametrize("encoding", ["statefree", "chunk"])
def test_statefree_sees_cameras_only_and_chunk_the_ft(tiny_checkpoint, train_dataset, encoding):
    """statefree (Zhao 2025, "no state"): the network's state ++ F/T input is all zeros for any
    episode, so its targets do not depend on the F/T; chunk (the paper's 0/Chunk) passes the F/T:
    another F/T history changes its targets."""
    pol = policy_lib.load(tiny_checkpoint(encoding))
    params = {**pol.params, "envelope": {k: jnp.asarray(v) for k, v in OPEN.items()}}
    ds = jd.open_dataset(train_dataset)
    rng = np.random.default_rng(5)
    inputs = jax.jit(pol.core.model_inputs)
    for ep in (0, 3):
        observations = _episode_obs(ds, ep=ep, steps=4)
        carry = pol.core.init(observations[0])
        for o in observations:
            x = inputs(params, carry, o)
            proprio = np.concatenate([np.asarray(x["state"]), np.asarray(x["ft"])])
            assert proprio.shape == (16,)
            if encoding == "statefree":
                assert np.all(proprio == 0), proprio
            else:  # rails zero, the rest (and the F/T) as recorded
                assert np.all(proprio[:2] == 0) and np.any(proprio[10:] != 0)
        base = _rollout_targets(pol, params, observations)
        other = _with_ft(observations, rng.normal(0, 20, (len(observations), 6)).astype(np.float32))
        moved = _rollout_targets(pol, params, other)
        if encoding == "statefree":
            np.testing.assert_array_equal(moved, base)
        else:
            assert np.abs(moved - base).max() > 1e-6


def test_the_numpy_policy_and_its_export_metadata_follow_the_same_chain(tiny_checkpoint,
                                                                       train_dataset):
    """The numpy policy (what `jaxact.export` writes) builds statefree's inputs with the same
    Chain: all zeros, targets independent of the F/T, and equal to the JAX policy's."""
    from jaxact import export as ex, numpy_policy as npp

    pol = policy_lib.load(tiny_checkpoint("statefree"))
    meta = ex.policy_metadata(pol, "npz")
    assert meta["checkpoint_schema"] == 3 and meta["chain"]["encoding"] == "statefree"
    weights = ex.inference_weights(pol.params["model"], pol.core.act_cfg, pol.core.image_shape)
    exported = npp.NumpyPolicy.from_weights(weights, meta)
    observations = _episode_obs(jd.open_dataset(train_dataset), ep=1, steps=4)
    first = exported.check_obs(observations[0])
    carry = {"s0": first["state"], "ft0": first["ft"]}
    for o in observations:
        x = exported.model_inputs(carry, exported.check_obs(o))
        assert np.all(x["state"] == 0) and np.all(x["ft"] == 0) and x["ft"].shape == (6,)
    other = _with_ft(observations, np.random.default_rng(2).normal(0, 20, (4, 6)).astype(np.float32))
    acted = []
    for obs_list in (observations, other):
        exported.reset()
        acted.append(np.asarray([exported.act(o) for o in obs_list]))
    np.testing.assert_array_equal(acted[0], acted[1])
    pol.reset()
    np.testing.assert_allclose(acted[0], np.asarray([pol.act(o) for o in observations]), atol=1e-5)
    # an export of a schema-2 statefree checkpoint (written before exports recorded the schema)
    old = {k: v for k, v in meta.items() if k != "checkpoint_schema"}
    with pytest.raises(ValueError, match=r"p.npz: a policy of encoding 'statefree' from "
                                         r"checkpoint schema 2"):
        npp.NumpyPolicy.from_weights(weights, old, "p.npz")


def test_a_schema_2_statefree_checkpoint_is_refused_and_other_schema_2_ones_load(
        eps_policy, tiny_checkpoint, train_dataset):
    """Schema 3 changed what statefree means (it fed the F/T before): its schema-2 checkpoints
    are refused with the reason; the other encodings' schema-2 checkpoints act as before."""
    from jaxact.checkpoint import CHECKPOINT_SCHEMA

    assert CHECKPOINT_SCHEMA == 3
    free = policy_lib.load(tiny_checkpoint("statefree"))
    assert free.meta["schema_version"] == 3 and free.meta["data"]["encoding"] == "statefree"
    with pytest.raises(ValueError, match=r"runs/old: a policy of encoding 'statefree' from "
                                         r"checkpoint schema 2: its policy was trained on the F/T"):
        policy_lib.from_checkpoint(free.params["model"], {**free.meta, "schema_version": 2},
                                   source="runs/old")
    old_eps = policy_lib.from_checkpoint(eps_policy.params["model"],
                                         {**eps_policy.meta, "schema_version": 2})
    obs = _episode_obs(jd.open_dataset(train_dataset), steps=3)
    np.testing.assert_array_equal(_rollout_targets(old_eps, old_eps.params, obs),
                                  _rollout_targets(eps_policy, eps_policy.params, obs))


def test_act_equals_the_functional_core_and_vmaps(eps_policy, train_dataset):
    pol = eps_policy
    ds = jd.open_dataset(train_dataset)
    observations = _episode_obs(ds, ep=1)
    pol.reset()
    acted = np.asarray([pol.act(o) for o in observations])
    np.testing.assert_allclose(acted, _rollout_targets(pol, pol.params, observations), atol=1e-6)
    assert pol.clamp_counts.shape == (10,)
    # three worlds at once (vmap over carry and observation) equal three single worlds
    worlds = [_episode_obs(ds, ep=e, steps=2) for e in (0, 1, 2)]
    stack = lambda items: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *items)  # noqa: E731
    carry = jax.vmap(pol.init)(stack([w[0] for w in worlds]))
    step = jax.jit(jax.vmap(pol.step, in_axes=(None, 0, 0)))
    for t in range(2):
        carry, targets = step(pol.params, carry, stack([w[t] for w in worlds]))
    singles = [_rollout_targets(pol, pol.params, w)[-1] for w in worlds]
    np.testing.assert_allclose(np.asarray(targets), np.asarray(singles), atol=1e-5)


def test_chunk_mode_policy_requeries_every_k(eps_policy, train_dataset):
    pol = eps_policy.with_exec("chunk:3")
    ds = jd.open_dataset(train_dataset)
    observations = _episode_obs(ds, steps=7)
    pol.reset()
    out = [pol.act(o) for o in observations]
    carry = pol.init(observations[0])
    manual = []
    for t, obs in enumerate(observations):
        if t % 3 == 0:
            carry = pol.query(pol.params, carry, obs)
        carry, target = pol.emit(pol.params, carry, obs)
        manual.append(np.asarray(target))
    np.testing.assert_allclose(np.asarray(out), np.asarray(manual), atol=1e-6)


def test_policy_refuses_bad_observations_and_checkpoints(eps_policy, train_dataset, tmp_path):
    pol = eps_policy
    ds = jd.open_dataset(train_dataset)
    good = _episode_obs(ds, steps=1)[0]
    cases = {
        "lacks cameras \\['wrist'\\]": {**good, "images": {c: good["images"][c] for c in ("head_left", "head_right")}},
        "obs\\['state'\\] must be a \\(10,\\)": {**good, "state": good["state"][:9]},
        "must be \\(32, 32, 3\\)": {**good, "images": {**good["images"], "wrist": np.zeros((16, 16, 3), np.uint8)}},
        "must be uint8": {**good, "images": {**good["images"], "wrist": good["images"]["wrist"].astype(np.float32)}},
        "non-finite": {**good, "state": np.where(np.arange(10) == 3, np.nan, good["state"])},
        "lacks \\['ft'\\]": {k: v for k, v in good.items() if k != "ft"},
    }
    for message, obs in cases.items():
        with pytest.raises(ValueError, match=message):
            pol.act(obs)
    old = {k: v for k, v in pol.meta.items() if k != "schema_version"}
    with pytest.raises(ValueError, match=r"schema 1, this jaxact reads schemas \[2, 3\]"):
        policy_lib.from_checkpoint(pol.params["model"], old)
    with pytest.raises(ValueError, match="newer than this jaxact"):
        policy_lib.from_checkpoint(pol.params["model"], {**pol.meta, "schema_version": 99})
    with pytest.raises(ValueError, match="not a jaxact run"):
        policy_lib.load(tmp_path)
    with pytest.raises(ValueError, match="no such run"):
        policy_lib.load(tmp_path / "nope")


def test_a_weights_file_acts_as_its_checkpoint(eps_policy, tiny_checkpoint, train_dataset,
                                                tmp_path):
    """What a device job brings back (`python -m jaxact.checkpoint weights`) is a policy of its
    own: a float32 file acts exactly as the run it came from, a bfloat16 one as the run's
    weights rounded to bfloat16 do; the evaluator reads its metadata without the params."""
    from jaxact import checkpoint, evaluate
    from jaxact.numpy_policy import bfloat16_bits_to_float32

    run = tiny_checkpoint("eps")
    f32, bf16 = tmp_path / "w32.npz", tmp_path / "w16.npz"
    checkpoint.save_weights(run, f32, dtype="float32")
    checkpoint.save_weights(run, bf16, dtype="bfloat16")
    observations = _episode_obs(jd.open_dataset(train_dataset), ep=2)
    want = _rollout_targets(eps_policy, eps_policy.params, observations)
    from_f32 = policy_lib.load(f32)
    assert from_f32.step_number == eps_policy.step_number and from_f32.source == str(f32)
    np.testing.assert_array_equal(_rollout_targets(from_f32, from_f32.params, observations), want)
    rounded = jax.tree_util.tree_map(
        lambda a: jnp.asarray(bfloat16_bits_to_float32(checkpoint.bfloat16_bits(a))),
        eps_policy.params)
    from_bf16 = policy_lib.load(bf16, exec="chunk:4")
    assert from_bf16.core.mode == execution.ExecMode.parse("chunk:4", from_bf16.core.act_cfg.chunk)
    np.testing.assert_allclose(
        _rollout_targets(from_bf16.with_exec("ensemble"), from_bf16.params, observations),
        _rollout_targets(eps_policy, {**eps_policy.params, "model": rounded["model"]},
                         observations), atol=1e-6)
    # ... and both are the same compiled program as the checkpoint (the restore's mesh does not
    # follow the params into the policy).
    carry = eps_policy.init(observations[0])
    texts = {jax.jit(p.core.predict).lower(p.params, carry, observations[0]).as_text()
             for p in (eps_policy, from_f32, from_bf16.with_exec("ensemble"))}
    assert len(texts) == 1
    meta = evaluate._read_meta(bf16, None)
    assert meta["step"] == eps_policy.step_number and meta["weights_file"]["dtype"] == "bfloat16"
    with pytest.raises(ValueError, match=r"w16.npz: a weights file of step 2, but step=7"):
        policy_lib.load(bf16, step=7)
    junk = tmp_path / "junk.npz"
    np.savez(junk, a=np.zeros(3))
    with pytest.raises(ValueError, match=r"junk.npz: not a jaxact weights file"):
        policy_lib.load(junk)
    assert evaluate._read_meta(junk, None) is None


def test_policy_acts_on_the_simulator(eps_policy):
    """Done-when of the chain-and-policy issue: a checkpoint acts on env.observe(state)."""
    import sims

    env = sims.make("bottle_recovery", image_size=32)
    layout = env.sample_layout(jax.random.PRNGKey(0), split="id", environment="A")
    state = jax.jit(env.reset)(jax.random.PRNGKey(1), layout)
    obs = jax.device_get(jax.jit(env.observe)(state))
    pol = eps_policy
    pol.reset()
    targets = pol.act(obs)
    assert targets.shape == (10,) and np.all(np.isfinite(targets))
    assert np.all(targets >= pol.envelope.lower) and np.all(targets <= pol.envelope.upper)
    assert np.all(np.abs(targets - obs["state"]) <= pol.envelope.max_delta + 1e-6)


def test_a_hair_past_the_open_gripper_is_clamped_but_not_counted():
    """The demonstrations command the gripper's limits exactly; a policy's 0.4 mm overshoot of
    the open limit is clamped to it and not counted as a clamp; a joint's target 0.1 beyond
    its envelope distance (0.5) is both."""
    env = execution.Envelope([0.0, -1.0], [0.045, 1.0], [0.036, 0.5])
    state = np.float32([0.0445, 0.0])
    out, counted = env.clamp(np.float32([0.0454, 0.2]), state, np)
    np.testing.assert_allclose(out, [0.045, 0.2])
    assert not counted.any()
    out, counted = env.clamp(np.float32([0.0445, 0.6]), state, np)
    np.testing.assert_allclose(out, [0.0445, 0.5])
    assert counted.tolist() == [False, True]
