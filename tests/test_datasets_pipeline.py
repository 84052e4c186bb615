"""ACT batch pipeline: batch contents against numpy recomputations, statistics over the encoded
split, determinism in (seed, step), the episode split, on-device rendering and augmentation."""

import json
import warnings

import numpy as np
import pytest

import jaxact.datasets as jd
import jax
import jax.numpy as jnp
from jaxact import normalize
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST

CHUNK, BATCH, IMG = 6, 16, (8, 8)
RAILS = list(GHOST.rail_dims)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    eps = make_episodes(7, length=(4, 15), image_shape=IMG, seed=3)
    return jd.write_dataset(tmp_path_factory.mktemp("ds") / "d", eps, GHOST, source="test")


@pytest.fixture(scope="module")
def split(dataset):
    return jd.split_episodes(dataset, val_fraction=0.3, seed=1)


def _pipe(ds, episodes, encoding, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # some episodes are shorter than the chunk on purpose
        return jd.BatchPipeline(ds, episodes=episodes, encoding=encoding, chunk=CHUNK,
                                batch_size=BATCH, **kw)


@pytest.fixture(scope="module")
def eps_pipe(dataset, split):
    return _pipe(dataset, split[0], "eps")


@pytest.fixture(scope="module")
def chunk_pipe(dataset, split):
    return _pipe(dataset, split[0], "chunk", norm_mode="min_max")


# Independent numpy versions of the encodings (seed paper §III).
def np_encode(name, s, s0, actions):
    s_in, a_in = s.copy(), actions.copy()
    if name == "eps":
        s_in[..., RAILS] -= s0[..., RAILS]
        a_in[..., RAILS] -= s0[..., None, RAILS]
    elif name == "chunk":
        s_in[..., RAILS] = 0
        a_in[..., RAILS] -= s[..., None, RAILS]
    return s_in, a_in


def _expected_sample(ds, e, t):
    ep = ds.episode(int(e))
    T = len(ep["state"])
    k = np.arange(CHUNK)
    mask = t + k < T
    idx = np.minimum(t + k, T - 1)  # padding repeats the last action
    return ep["state"][t], ep["state"][0], ep["ft"][t] - ep["ft"][0], ep["action"][idx], mask, \
        ep["images"]


def test_batch_matches_the_contract(eps_pipe):
    b = eps_pipe.batch(0)
    want = {
        "images": ((BATCH, 3, *IMG, 3), np.uint8), "state": ((BATCH, 10), np.float32),
        "ft": ((BATCH, 6), np.float32), "actions": ((BATCH, CHUNK, 10), np.float32),
        "action_mask": ((BATCH, CHUNK), np.bool_), "state_raw": ((BATCH, 10), np.float32),
        "state0": ((BATCH, 10), np.float32),
    }
    for k, (shape, dtype) in want.items():
        assert b[k].shape == shape and b[k].dtype == dtype, k


@pytest.mark.parametrize("name", ["eps", "chunk"])
def test_batch_values_equal_numpy_recomputation(name, eps_pipe, chunk_pipe, dataset, split):
    pipe = {"eps": eps_pipe, "chunk": chunk_pipe}[name]
    st, mode = pipe.stats, pipe.norm_mode
    for step in (0, 7):
        b = jax.device_get(pipe.batch(step))
        assert set(b["episode_index"].tolist()) <= set(split[0].tolist())
        state = normalize.unnormalize(b["state"], st["state"], mode, xp=np)
        actions = normalize.unnormalize(b["actions"], st["action"], mode, xp=np)
        ft = normalize.unnormalize(b["ft"], st["ft"], mode, xp=np)
        for i, (e, t) in enumerate(zip(b["episode_index"], b["frame_index"])):
            s, s0, ft_want, act, mask, images = _expected_sample(dataset, e, t)
            s_in, a_in = np_encode(name, s, s0, act)
            np.testing.assert_array_equal(b["state_raw"][i], s)
            np.testing.assert_array_equal(b["state0"][i], s0)
            np.testing.assert_allclose(state[i], s_in, atol=1e-5)
            np.testing.assert_allclose(actions[i], a_in, atol=1e-5)
            np.testing.assert_allclose(ft[i], ft_want, atol=1e-4)
            np.testing.assert_array_equal(b["action_mask"][i], mask)
            for c, cam in enumerate(GHOST.cameras):
                np.testing.assert_array_equal(b["images"][i, c], images[cam][t])


def _numpy_stats(ds, episodes, name):
    states, actions, masks, fts = [], [], [], []
    for e in episodes:
        T = int(ds.episode_lengths[e])
        for t in range(T):
            s, s0, ft, act, mask, _ = _expected_sample(ds, e, t)
            s_in, a_in = np_encode(name, s, s0, act)
            states.append(s_in), actions.append(a_in), masks.append(mask), fts.append(ft)
    return np.array(states), np.array(actions), np.array(masks), np.array(fts)


@pytest.mark.parametrize("name", ["eps", "chunk"])
def test_stats_are_over_the_encoded_train_split(name, eps_pipe, chunk_pipe, dataset, split):
    pipe = {"eps": eps_pipe, "chunk": chunk_pipe}[name]
    states, actions, masks, fts = _numpy_stats(dataset, split[0], name)
    real = actions[masks]  # padded steps excluded
    assert pipe.stats["action"].count == real.shape[0] == masks.sum()
    assert pipe.stats["state"].count == len(states) == dataset.episode_lengths[split[0]].sum()
    np.testing.assert_allclose(pipe.stats["action"].mean, real.mean(0), atol=1e-6)
    np.testing.assert_allclose(pipe.stats["action"].std, real.std(0), atol=1e-6)
    np.testing.assert_allclose(pipe.stats["action"].max, real.max(0), atol=1e-6)
    np.testing.assert_allclose(pipe.stats["state"].mean, states.mean(0), atol=1e-6)
    np.testing.assert_allclose(pipe.stats["ft"].std, fts.std(0), atol=1e-5)
    if name == "chunk":  # rails hidden from the state: exactly zero
        assert np.all(pipe.stats["state"].max[RAILS] == 0)


def test_batch_is_a_pure_function_of_seed_and_step(eps_pipe, dataset, split):
    again = _pipe(dataset, split[0], "eps", stats=eps_pipe.stats)
    for step in (3, 11):
        a, b = jax.device_get(eps_pipe.batch(step)), jax.device_get(again.batch(step))
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # Resuming at step 2 through the prefetching iterator reproduces batch(2), batch(3), ...
    for step, got in eps_pipe.iterate(start=2, stop=5, prefetch=2):
        want = eps_pipe.batch(step)
        for k in want:
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=k)
    other = _pipe(dataset, split[0], "eps", seed=1, stats=eps_pipe.stats)
    rows = lambda p: dataset.episode_starts[p.sample_indices(3)[0]] + p.sample_indices(3)[1]  # noqa
    assert not np.array_equal(rows(eps_pipe), rows(other))  # another seed, another data order


def test_batch_without_images(eps_pipe, dataset, split):
    lean = _pipe(dataset, split[0], "eps", stats=eps_pipe.stats, load_images=False)
    assert "images" not in lean.host_batch(2)
    a, b = jax.device_get(lean.batch(2)), jax.device_get(eps_pipe.batch(2))
    assert "images" not in a
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_sharded_batch_equals_unsharded(eps_pipe, dataset, split):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    mesh = Mesh(np.array(jax.devices()), ("data",))
    sharding = NamedSharding(mesh, P("data"))
    sharded = _pipe(dataset, split[0], "eps", stats=eps_pipe.stats, sharding=sharding)
    got, want = sharded.batch(1), eps_pipe.batch(1)
    for k in want:
        assert got[k].sharding.is_equivalent_to(sharding, got[k].ndim), k
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=k)


def test_sampling_is_uniform_over_frames(eps_pipe, dataset, split):
    counts = np.zeros(dataset.num_episodes)
    steps = 300
    for step in range(steps):
        e, t = eps_pipe.sample_indices(step)
        assert np.all(t < dataset.episode_lengths[e]) and np.all(t >= 0)
        np.add.at(counts, e, 1)
    lengths = dataset.episode_lengths[split[0]]
    expected = steps * BATCH * lengths / lengths.sum()
    chi2 = (((counts[split[0]] - expected) ** 2) / expected).sum()
    assert counts[split[1]].sum() == 0
    assert chi2 < 25  # dof = 4; P(chi2 > 25) < 1e-4


def test_split_is_episode_wise_and_seeded(dataset):
    tr, va = jd.split_episodes(dataset, val_fraction=0.3, seed=5)
    assert len(va) == 2 and len(tr) == 5
    assert sorted(np.concatenate([tr, va]).tolist()) == list(range(dataset.num_episodes))
    tr2, va2 = jd.split_episodes(dataset, val_fraction=0.3, seed=5)
    np.testing.assert_array_equal(va, va2)
    assert len(jd.split_episodes(dataset, 0.0)[1]) == 0
    assert len(jd.split_episodes(dataset, 0.01)[1]) == 1  # at least one validation episode
    with pytest.raises(ValueError, match="val_fraction"):
        jd.split_episodes(dataset, 1.0)


def test_meta_carries_what_a_checkpoint_needs(eps_pipe, dataset, split):
    meta = json.loads(json.dumps(eps_pipe.meta()))
    assert meta["encoding"] == "eps" and meta["chunk"] == CHUNK and meta["norm_mode"] == "mean_std"
    assert meta["spec"] == GHOST.to_dict() and meta["image_shape"] == list(IMG)
    restored = jd.stats_from_meta(meta)
    assert restored == eps_pipe.stats
    assert normalize.from_json(meta["stats"]) == eps_pipe.stats
    # A validation pipeline built from the checkpoint's stats applies the same transform.
    val = _pipe(dataset, split[1], "eps", stats=meta["stats"])
    assert val.stats == eps_pipe.stats
    assert set(np.asarray(val.batch(0)["episode_index"]).tolist()) <= set(split[1].tolist())


def test_short_episodes_warn_and_pad(tmp_path):
    ds = jd.write_dataset(tmp_path / "d", make_episodes(2, length=3), GHOST)
    with pytest.warns(UserWarning, match=r"2 episode\(s\) shorter than the action chunk \(6"):
        pipe = jd.BatchPipeline(ds, chunk=CHUNK, batch_size=4)
    b = jax.device_get(pipe.batch(0))
    np.testing.assert_array_equal(b["action_mask"].sum(1), 3 - b["frame_index"])


# ---------------------------------------------------------------------------------------------
# augmentation


def test_shift_is_an_edge_padded_translation():
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (5, 2, 8, 8, 3), dtype=np.uint8)
    cfg = jd.AugmentConfig(shift=2)
    out = np.asarray(jax.jit(lambda x, k: jd.augment_images(x, k, cfg))(imgs, jax.random.PRNGKey(0)))
    offsets = set()
    for img, got in zip(imgs.reshape(-1, 8, 8, 3), out.reshape(-1, 8, 8, 3)):
        padded = np.pad(img, ((2, 2), (2, 2), (0, 0)), mode="edge")
        hits = [(dy, dx) for dy in range(5) for dx in range(5)
                if np.array_equal(padded[dy:dy + 8, dx:dx + 8], got)]
        assert hits, "output is not a translation of the input"
        offsets.add(hits[0])
    assert len(offsets) > 1  # images draw their own offsets


def test_crop_zooms_in_and_colour_jitter_scales():
    ramp = np.broadcast_to((np.arange(16) * 8).astype(np.uint8)[None, :, None], (16, 16, 3))
    imgs = np.stack([ramp] * 6)
    out = np.asarray(jd.augment_images(imgs, jax.random.PRNGKey(1), jd.AugmentConfig(crop=0.5)))
    slopes = []
    for got in out.astype(float):
        # Zooming into a crop of side fraction s in [0.5, 1] makes a ramp of slope 8 px^-1 flatter
        # by s: one output pixel spans s input pixels.
        slope = np.diff(got[8, 2:14, 0]).mean()
        assert 8 * 0.5 - 0.5 <= slope <= 8 + 0.5
        slopes.append(slope)
        assert np.all(np.ptp(got[:, 4:12, 0], axis=0) <= 1)  # still constant down each column
    assert min(slopes) < 7 and np.ptp(slopes) > 0.5  # each image draws its own crop
    img = np.random.default_rng(2).integers(20, 200, (4, 8, 8, 3), dtype=np.uint8)
    out = np.asarray(jd.augment_images(img, jax.random.PRNGKey(2), jd.AugmentConfig(brightness=0.2)))
    for x, y in zip(img.astype(float), out.astype(float)):
        f = (y * x).sum() / (x * x).sum()  # least-squares brightness factor
        assert 0.8 - 1e-3 <= f <= 1.2 + 1e-3
        np.testing.assert_allclose(y, np.clip(np.round(x * f), 0, 255), atol=1.01)


def test_pipeline_augmentation_is_reproducible(dataset, split, eps_pipe):
    aug = _pipe(dataset, split[0], "eps", stats=eps_pipe.stats,
                augment={"shift": 1, "brightness": 0.3, "contrast": 0.2, "saturation": 0.2})
    a, b, plain = aug.batch(4)["images"], aug.batch(4)["images"], eps_pipe.batch(4)["images"]
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(a), np.asarray(plain))
    np.testing.assert_array_equal(np.asarray(aug.batch(4)["state"]), np.asarray(eps_pipe.batch(4)["state"]))
    with pytest.raises(ValueError, match="unknown options"):
        _pipe(dataset, split[0], "eps", stats=eps_pipe.stats, augment={"blur": 1})



def test_pipeline_batch_key_is_fold_in_of_seed_and_step(dataset, split, eps_pipe):
    # The pipeline derives a batch's key inside its jitted program (no host-side key ops per
    # step): the draws must be those of fold_in(PRNGKey(seed), step), as computed outside.
    from jaxact.datasets.pipeline import device_batch

    aug = _pipe(dataset, split[0], "eps", stats=eps_pipe.stats, seed=3,
                augment={"shift": 1, "brightness": 0.3})
    step = 7
    key = jax.random.fold_in(jax.random.PRNGKey(3), step)
    ref = jax.jit(lambda h, k, st: device_batch(aug.chain, aug.augment, None, (0, BATCH), 0.0,
                                                h, k, st))(aug.host_batch(step), key,
                                                           aug.chain.stats_arrays())
    got = aug.batch(step)
    for k in ("images", "state", "actions"):
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(ref[k]))
    assert not np.array_equal(np.asarray(got["images"]), np.asarray(aug.batch(step + 1)["images"]))


def test_every_encoding_compiles_one_device_program_and_matches_its_static_encoding(
        dataset, split):
    """The encoding reaches the jitted device part as traced flags (as in the policy), so the
    four encodings lower to the same program -- one compilation, shared by a study's processes
    through the persistent cache -- and each batch equals the named (static) encoding's."""
    from jaxact.datasets.pipeline import device_batch

    step, programs = 5, set()
    for name in ("abs", "eps", "chunk", "statefree"):
        pipe = _pipe(dataset, split[0], name, seed=2, augment={"shift": 1})
        host = pipe.host_batch(step)
        args = (host, np.uint32(step), pipe._stats_arrays, pipe._encoding_flags)
        programs.add(pipe._device_fn.lower(*args).as_text())
        got = pipe.batch(step)
        key = jax.random.fold_in(jax.random.PRNGKey(2), step)
        static = jax.jit(lambda h, k, st: device_batch(pipe.chain, pipe.augment, None,
                                                       (0, BATCH), 0.0, h, k, st))(
            host, key, pipe.chain.stats_arrays())
        assert sorted(got) == sorted(static)
        for k in got:
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(static[k]), err_msg=k)
    assert len(programs) == 1


# ---------------------------------------------------------------------------------------------
# on-device rendering from stored sim state

SIM_HW = 12


def square_render(sim):
    """A coloured 3x3 square at (qpos[0], qpos[1]) px, moved right by 2 px per camera index."""
    ys = jnp.arange(SIM_HW)[:, None]
    xs = jnp.arange(SIM_HW)[None, :]
    cams = []
    for c in range(3):
        y0 = sim["qpos"][:, 0, None, None]
        x0 = sim["qpos"][:, 1, None, None] + 2 * c
        inside = (ys >= y0) & (ys < y0 + 3) & (xs >= x0) & (xs < x0 + 3)
        cams.append(jnp.where(inside[..., None], sim["colour"][:, None, None, :], 0))
    return jnp.stack(cams, 1).astype(jnp.uint8)


def numpy_square(qpos, colour):
    out = np.zeros((3, SIM_HW, SIM_HW, 3), np.uint8)
    y, x = int(qpos[0]), int(qpos[1])
    for c in range(3):
        out[c, y:y + 3, x + 2 * c:x + 2 * c + 3] = colour
    return out


def _sim_dataset(path):
    """Episodes that store a square's position and colour instead of images."""
    rng = np.random.default_rng(4)
    eps = make_episodes(3, length=(5, 9), seed=4)
    for e in eps:
        T = len(e["state"])
        e["sim"] = {"qpos": np.stack([rng.integers(0, 9, T), rng.integers(0, 5, T)], 1).astype(np.float32)}
        e["sim_episode"] = {"colour": rng.integers(50, 255, 3).astype(np.uint8)}
    return jd.write_dataset(path, eps, GHOST, render_shape=(SIM_HW, SIM_HW))


def test_render_fn_draws_images_from_sim_state_on_device(tmp_path):
    ds = _sim_dataset(tmp_path / "d")
    assert not ds.stores_images and ds.image_shape == (SIM_HW, SIM_HW)
    pipe = _pipe(ds, None, "eps", render_fn=square_render)
    b = jax.device_get(pipe.batch(0))
    assert b["images"].shape == (BATCH, 3, SIM_HW, SIM_HW, 3) and b["images"].dtype == np.uint8
    for i, (e, t) in enumerate(zip(b["episode_index"], b["frame_index"])):
        ep = ds.episode(int(e))
        want = numpy_square(ep["sim"]["qpos"][t], ep["sim_episode"]["colour"])
        np.testing.assert_array_equal(b["images"][i], want)
    with pytest.raises(ValueError, match=r"render_fn returned \(16, 3, 12, 12, 3\) float32"):
        _pipe(ds, None, "eps", render_fn=lambda s: square_render(s).astype(jnp.float32))


def test_a_share_of_the_rows_is_those_rows_of_the_whole_batch(tmp_path):
    """A process that builds rows lo..hi-1 (multi-process training) gets exactly those rows of
    the whole batch: same samples, same rendering, same augmentation draws; and nothing else
    is gathered."""
    ds = _sim_dataset(tmp_path / "d")
    aug = {"shift": 2, "brightness": 0.3, "contrast": 0.2}
    whole = _pipe(ds, None, "eps", render_fn=square_render, augment=aug)
    share = _pipe(ds, None, "eps", render_fn=square_render, augment=aug, stats=whole.stats,
                  rows=(5, 11))
    assert share.host_batch(3)["state"].shape[0] == 6
    for step in (0, 3):
        got, want = jax.device_get(share.batch(step)), jax.device_get(whole.batch(step))
        for k in want:
            np.testing.assert_array_equal(got[k], want[k][5:11], err_msg=f"{k}, step {step}")
    for bad in ((4, 4), (-1, 3), (0, BATCH + 1)):
        with pytest.raises(ValueError, match="is not a range of rows"):
            _pipe(ds, None, "eps", render_fn=square_render, stats=whole.stats, rows=bad)


# ------------------------------------------------------------- every encoding (issue 18)
def np_encode_every(name, s, s0, actions):
    """Independent numpy statement of all four encodings (seed paper §III, plus statefree)."""
    s_in, a_in = s.copy(), actions.copy()
    if name == "abs":
        pass
    elif name == "eps":
        s_in[..., RAILS] -= s0[..., RAILS]
        a_in[..., RAILS] -= s0[..., None, RAILS]
    elif name == "chunk":
        s_in[..., RAILS] = 0
        a_in[..., RAILS] -= s[..., None, RAILS]
    elif name == "statefree":
        s_in[...] = 0  # no proprioception at all
        a_in[..., RAILS] -= s[..., None, RAILS]
    else:
        raise AssertionError(name)
    return s_in, a_in


@pytest.mark.parametrize("name", ["abs", "eps", "chunk", "statefree"])
def test_batch_of_every_encoding_equals_numpy(name, dataset, split):
    """Each encoding's batch, unnormalized with its own statistics, equals the numpy encoding of
    the sampled frames; its statistics are those of the encoded training split. (statefree's
    F/T input is left to its own test: what it should see is being decided separately.)"""
    from jaxact import encodings

    assert set(encodings.names()) == {"abs", "eps", "chunk", "statefree"}
    pipe = _pipe(dataset, split[0], name)
    st, mode = pipe.stats, pipe.norm_mode
    # Statistics over the encoded training split, padding excluded.
    states, actions, masks = [], [], []
    for e in split[0]:
        for t in range(int(dataset.episode_lengths[e])):
            s, s0, _, act, mask, _ = _expected_sample(dataset, e, t)
            s_in, a_in = np_encode_every(name, s, s0, act)
            states.append(s_in), actions.append(a_in), masks.append(mask)
    states, actions, masks = np.array(states), np.array(actions), np.array(masks)
    np.testing.assert_allclose(st["state"].mean, states.mean(0), atol=1e-6)
    np.testing.assert_allclose(st["action"].mean, actions[masks].mean(0), atol=1e-6)
    np.testing.assert_allclose(st["action"].std, actions[masks].std(0), atol=1e-6)
    b = jax.device_get(pipe.batch(4))
    state = normalize.unnormalize(b["state"], st["state"], mode, xp=np)
    acts = normalize.unnormalize(b["actions"], st["action"], mode, xp=np)
    for i, (e, t) in enumerate(zip(b["episode_index"], b["frame_index"])):
        s, s0, ft_want, act, mask, images = _expected_sample(dataset, e, t)
        s_in, a_in = np_encode_every(name, s, s0, act)
        np.testing.assert_allclose(state[i], s_in, atol=1e-5)
        np.testing.assert_allclose(acts[i], a_in, atol=1e-5)
        np.testing.assert_array_equal(b["action_mask"][i], mask)
        np.testing.assert_array_equal(b["state_raw"][i], s)
        np.testing.assert_array_equal(b["state0"][i], s0)
        np.testing.assert_array_equal(b["images"][i, 1], images[GHOST.cameras[1]][t])
        if name != "statefree":
            ft = normalize.unnormalize(b["ft"][i], st["ft"], mode, xp=np)
            np.testing.assert_allclose(ft, ft_want, atol=1e-4)
    if name in ("chunk", "statefree"):  # the hidden state reaches the model as exactly zero
        hidden = RAILS if name == "chunk" else slice(None)
        assert np.all(np.asarray(b["state"])[:, hidden] == 0)


def test_s0_noise_moves_the_reference_of_state_and_targets_together(dataset, split, eps_pipe):
    """--s0-noise (an ablation): each sample's s0 moves on the rails by one N(0, sigma^2) draw,
    shared by its state and its whole chunk; nothing else changes."""
    sigma = 0.05
    noisy = _pipe(dataset, split[0], "eps", stats=eps_pipe.stats, s0_noise=sigma)
    a, b = jax.device_get(noisy.batch(2)), jax.device_get(eps_pipe.batch(2))
    st, ac = eps_pipe.stats["state"], eps_pipe.stats["action"]
    s_scale = np.maximum(st.std, st.floor)
    a_scale = np.maximum(ac.std, ac.floor)
    shift_s = (a["state"] - b["state"]) * s_scale  # = -(noise) on the rails, 0 elsewhere
    shift_a = (a["actions"] - b["actions"]) * a_scale
    others = [d for d in range(10) if d not in RAILS]
    np.testing.assert_allclose(shift_s[:, others], 0, atol=1e-6)
    np.testing.assert_allclose(shift_a[..., others], 0, atol=1e-6)
    np.testing.assert_allclose(shift_a[..., RAILS], np.repeat(shift_s[:, None, RAILS], CHUNK, 1),
                               atol=1e-5)
    noise = -shift_s[:, RAILS]
    assert 0.5 * sigma < noise.std() < 1.6 * sigma and abs(noise.mean()) < 3 * sigma / np.sqrt(noise.size)
    for k in ("images", "state0", "state_raw", "action_mask"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    share = _pipe(dataset, split[0], "eps", stats=eps_pipe.stats, s0_noise=sigma, rows=(3, 9))
    np.testing.assert_array_equal(jax.device_get(share.batch(2))["state"], a["state"][3:9])
