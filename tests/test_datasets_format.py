"""Native dataset format: write/read round trip, versioned appends, atomicity, multi-part reads."""

import json

import numpy as np
import pytest

import jaxact.datasets as jd
from jaxact.datasets import format as F
from jaxact.datasets.synthetic import make_episodes
from jaxact.spec import GHOST, RobotSpec


def _siblings(path):
    return sorted(p.name for p in path.parent.iterdir())


def _assert_episode_equal(got, want):
    for k in ("state", "action", "ft"):
        np.testing.assert_array_equal(got[k], want[k].astype(np.float32))
    if "images" in want:
        assert sorted(got["images"]) == sorted(want["images"])
        for c in want["images"]:
            np.testing.assert_array_equal(got["images"][c], want["images"][c])
    assert got["meta"] == want["meta"]


def test_round_trip_arrays_meta_and_spec(tmp_path):
    eps = make_episodes(4, length=(5, 12), image_shape=(6, 8), seed=1)
    eps[0]["sim"] = None  # optional groups may be None
    ds = jd.write_dataset(tmp_path / "d", eps, GHOST, source="unit-test", extra_meta={"k": 1})
    ds = jd.open_dataset(tmp_path / "d")
    assert ds.spec == GHOST
    assert ds.num_episodes == 4 and ds.image_shape == (6, 8) and ds.stores_images
    np.testing.assert_array_equal(ds.episode_lengths, [len(e["state"]) for e in eps])
    assert ds.num_frames == sum(len(e["state"]) for e in eps)
    for i, e in enumerate(eps):
        _assert_episode_equal(ds.episode(i), e)
    meta = json.loads((tmp_path / "d" / "v000001" / "meta.json").read_text())
    assert meta["format_version"] == jd.FORMAT_VERSION and meta["source"] == "unit-test"
    assert meta["extra"] == {"k": 1} and meta["fps"] == GHOST.fps
    assert [c["name"] for c in meta["cameras"]] == list(GHOST.cameras)
    assert (tmp_path / "d" / "CURRENT").read_text().strip() == "v000001"
    # Arrays are plain .npy files, memory-mapped on read; index arrays agree with the layout.
    part = tmp_path / "d" / "parts" / "p000001"
    assert isinstance(ds.columns["state"].arrays[0], np.memmap)
    epi, fri = np.load(part / "episode_index.npy"), np.load(part / "frame_index.npy")
    np.testing.assert_array_equal(epi, np.repeat(np.arange(4), ds.episode_lengths))
    np.testing.assert_array_equal(fri, np.concatenate([np.arange(n) for n in ds.episode_lengths]))
    jd.validate_dataset(tmp_path / "d")
    # Nothing temporary is left beside the dataset.
    assert _siblings(tmp_path / "d") == ["d"]


def test_fps_override_and_no_ft_spec(tmp_path):
    spec = RobotSpec(("x", "z", "j"), (0, 1), ("cam",), fps=10.0, has_ft=False)
    eps = make_episodes(2, length=4, spec=spec, image_shape=(4, 4))
    ds = jd.write_dataset(tmp_path / "d", eps, spec, fps=30)
    assert ds.spec.fps == 30.0 and ds.fps == 30.0 and not ds.spec.has_ft
    assert "ft" not in ds.episode(0) and "ft" not in ds.columns


def test_append_makes_a_new_version_and_keeps_the_old(tmp_path):
    eps = make_episodes(5, length=(4, 9), image_shape=(4, 4), seed=2)
    path = tmp_path / "d"
    jd.write_dataset(path, eps[:3], GHOST, source="s")
    ds2 = jd.append_episodes(path, eps[3:])
    assert ds2.version == 2 and ds2.num_episodes == 5
    assert len(ds2.meta["parts"]) == 2
    for i, e in enumerate(eps):
        _assert_episode_equal(ds2.episode(i), e)
    # Old version is still complete and readable.
    ds1 = jd.open_dataset(path, version=1)
    assert ds1.num_episodes == 3
    _assert_episode_equal(ds1.episode(2), eps[2])
    # Global episode indices continue across parts; multi-part gathers equal the concatenation.
    jd.validate_dataset(path)
    col = ds2.columns["state"]
    whole = np.concatenate([e["state"] for e in eps])
    rows = np.random.default_rng(0).integers(0, len(whole), (7, 3))
    np.testing.assert_array_equal(col.take(rows), whole[rows])
    img = ds2.columns["images/wrist"]
    allimg = np.concatenate([e["images"]["wrist"] for e in eps])
    out = np.empty((7, 4, 4, 3), np.uint8)
    img.take(rows[:, 0], out=out)
    np.testing.assert_array_equal(out, allimg[rows[:, 0]])
    strided = np.zeros((7, 2, 4, 4, 3), np.uint8)  # the pipeline's (B, n_cam, ...) buffer
    img.copy_rows(rows[:, 0], strided[:, 1])
    np.testing.assert_array_equal(strided[:, 1], allimg[rows[:, 0]])
    assert not strided[:, 0].any()


def test_failed_append_leaves_the_dataset_untouched(tmp_path):
    eps = make_episodes(3, length=5, image_shape=(4, 4))
    path = tmp_path / "d"
    jd.write_dataset(path, eps[:2], GHOST)
    before = sorted(str(p.relative_to(path)) for p in path.rglob("*"))
    bad = dict(eps[2])
    bad["images"] = {c: im[:, :2] for c, im in eps[2]["images"].items()}  # wrong image size
    with pytest.raises(ValueError, match=r"episode 3, key 'images/head_left': image size 2x4, expected 4x4"):
        jd.append_episodes(path, [eps[2], bad])
    assert sorted(str(p.relative_to(path)) for p in path.rglob("*")) == before
    assert jd.open_dataset(path).version == 1


def test_append_checks_layout_against_the_dataset(tmp_path):
    path = tmp_path / "d"
    jd.write_dataset(path, make_episodes(2, length=5, image_shape=(4, 4)), GHOST)
    with pytest.raises(ValueError, match=r"episode 2, key 'images': missing, but the other"):
        jd.append_episodes(path, make_episodes(1, length=5, image_shape=None))


def test_failed_write_leaves_nothing(tmp_path):
    eps = make_episodes(2, length=5)
    eps[1]["action"] = eps[1]["action"][:, :9]
    with pytest.raises(ValueError, match=r"episode 1, key 'action': shape \(5, 9\), expected \(5, 10\)"):
        jd.write_dataset(tmp_path / "d", eps, GHOST)
    assert list(tmp_path.iterdir()) == []


def test_existing_path_needs_overwrite(tmp_path):
    path = tmp_path / "d"
    jd.write_dataset(path, make_episodes(1, length=3), GHOST)
    with pytest.raises(ValueError, match="already exists"):
        jd.write_dataset(path, make_episodes(1, length=3), GHOST)
    ds = jd.write_dataset(path, make_episodes(2, length=4), GHOST, overwrite=True)
    assert ds.num_episodes == 2 and _siblings(path) == ["d"]


def test_concurrent_append_is_refused(tmp_path):
    path = tmp_path / "d"
    jd.write_dataset(path, make_episodes(1, length=3), GHOST)
    with F._lock(path):  # another writer holds the lock (flock: per open file, so this counts)
        with pytest.raises(ValueError, match=r"\.lock: another writer is changing this dataset; "
                                             r"waited 0.1 s"):
            jd.append_episodes(path, make_episodes(1, length=3), lock_timeout=0.1)
    assert jd.open_dataset(path).version == 1
    # The lock file stays (an flock, released with its holder): no stale-lock step for the user.
    assert (path / F.LOCK_FILE).exists()
    assert jd.append_episodes(path, make_episodes(1, length=3)).num_episodes == 2


def test_sim_groups_round_trip(tmp_path):
    eps = make_episodes(3, length=(3, 6))
    for i, e in enumerate(eps):
        T = len(e["state"])
        e["sim"] = {"qpos": np.arange(T * 4, dtype=np.float64).reshape(T, 4) + i}
        e["sim_episode"] = {"layout": np.array([i, 2 * i], np.int32)}
    ds = jd.write_dataset(tmp_path / "d", eps, GHOST)
    assert ds.sim_keys == ("qpos",) and ds.sim_episode_keys == ("layout",) and ds.image_shape is None
    for i, e in enumerate(eps):
        got = ds.episode(i)
        np.testing.assert_array_equal(got["sim"]["qpos"], e["sim"]["qpos"])
        np.testing.assert_array_equal(got["sim_episode"]["layout"], e["sim_episode"]["layout"])
    ds = jd.append_episodes(tmp_path / "d", eps[:1])
    np.testing.assert_array_equal(ds.sim_episode["layout"].take(np.array([3, 1])), [[0, 0], [1, 2]])


def test_validate_and_info_commands(tmp_path, capsys):
    import subprocess
    import sys

    from jaxact.datasets.__main__ import main as cli

    jd.write_dataset(tmp_path / "d", make_episodes(3, length=(4, 6), image_shape=(4, 4)), GHOST,
                     source="cli-test")
    assert cli(["validate", str(tmp_path / "d")]) == 0
    assert "ok: Dataset(" in capsys.readouterr().out
    out = subprocess.run([sys.executable, "-m", "jaxact.datasets", "info", str(tmp_path / "d")],
                         capture_output=True, text=True, check=True).stdout
    info = json.loads(out)
    assert info["episodes"] == 3 and info["source"] == "cli-test" and info["image_shape"] == [4, 4]
    assert info["spec"] == GHOST.to_dict()
    assert cli(["validate", str(tmp_path / "nope")]) == 2
    assert "not a dataset directory" in capsys.readouterr().err


def test_compact_and_prune(tmp_path):
    path = tmp_path / "d"
    eps = make_episodes(6, length=(3, 7), image_shape=(4, 4), seed=9)
    for i, e in enumerate(eps):
        e["sim"] = {"qpos": np.full((len(e["state"]), 2), i, np.float32)}
        e["sim_episode"] = {"layout": np.array([i], np.int64)}
    jd.write_dataset(path, eps[:2], GHOST)
    for k in (2, 4):
        jd.append_episodes(path, eps[k:k + 2])
    v3 = jd.open_dataset(path)
    assert v3.version == 3 and len(v3.meta["parts"]) == 3
    ds = jd.compact_dataset(path)
    assert ds.version == 4 and [p["name"] for p in ds.meta["parts"]] == ["p000004"]
    for i, e in enumerate(eps):
        _assert_episode_equal(ds.episode(i), e)
        np.testing.assert_array_equal(ds.episode(i)["sim"]["qpos"], e["sim"]["qpos"])
        np.testing.assert_array_equal(ds.episode(i)["sim_episode"]["layout"], [i])
    jd.validate_dataset(path)
    # An append after compaction gets a fresh part name.
    ds = jd.append_episodes(path, [eps[0]])
    assert [p["name"] for p in ds.meta["parts"]] == ["p000004", "p000005"]
    removed = jd.prune_versions(path, keep=1)
    assert removed == ["v000001", "v000002", "v000003", "v000004",
                       "parts/p000001", "parts/p000002", "parts/p000003"]
    ds = jd.open_dataset(path)
    assert ds.num_episodes == 7 and jd.validate_dataset(path).version == 5
    with pytest.raises(ValueError, match="version 'v000003' not found"):
        jd.open_dataset(path, version=3)


# ------------------------------------------------------------------ episode origins (DAgger)
def _branch(e, rng):
    """An episode that continues another: its own s0 / F-T zero, not its first frame."""
    return {**e, "origin": {"state": rng.normal(size=10).astype(np.float32),
                            "ft": rng.normal(size=6).astype(np.float32)}}


def test_an_episode_origin_round_trips_and_raises_the_format_version(tmp_path):
    from conftest import digest

    rng = np.random.default_rng(5)
    eps = make_episodes(4, length=(5, 9), image_shape=(4, 4), seed=11)
    path = tmp_path / "d"
    ds = jd.write_dataset(path, eps[:2], GHOST)
    assert ds.meta["format_version"] == 1  # no origins: the format is unchanged
    np.testing.assert_array_equal(ds.origin_state, [e["state"][0] for e in eps[:2]])
    np.testing.assert_array_equal(ds.origin_ft, [e["ft"][0] for e in eps[:2]])
    branches = [_branch(eps[2], rng), eps[3]]
    ds = jd.append_episodes(path, branches)
    assert ds.meta["format_version"] == 2 and jd.open_dataset(path, version=1).meta["format_version"] == 1
    o = branches[0]["origin"]
    np.testing.assert_array_equal(ds.origin_state[2], o["state"])  # float32 through JSON: exact
    np.testing.assert_array_equal(ds.origin_ft[2], o["ft"])
    np.testing.assert_array_equal(ds.origin_state[3], eps[3]["state"][0])
    np.testing.assert_array_equal(ds.episode(2)["origin"]["state"], o["state"])
    assert "origin" not in ds.episode(3)
    jd.validate_dataset(path)
    ds = jd.compact_dataset(path)  # compaction keeps them
    np.testing.assert_array_equal(ds.origin_state[2], o["state"])
    assert ds.meta["format_version"] == 2
    # Bad origins are refused, naming the episode and key, and nothing is written.
    before = digest(path)
    for bad, match in (({"state": o["state"]}, r"episode 4, key 'origin': keys \['state'\], "
                        r"expected \['state', 'ft'\]"),
                       ({"state": o["state"][:9], "ft": o["ft"]}, r"key 'origin/state': shape \(9,\)"),
                       ({"state": np.full(10, np.nan), "ft": o["ft"]}, r"'origin/state': non-finite"),
                       ([1, 2], r"key 'origin': expected a dict")):
        with pytest.raises(ValueError, match=match):
            jd.append_episodes(path, [{**eps[0], "origin": bad}])
    assert digest(path) == before


def test_the_pipeline_encodes_a_branch_against_its_origin(tmp_path):
    rng = np.random.default_rng(6)
    eps = make_episodes(3, length=(6, 8), image_shape=(4, 4), seed=12)
    ds = jd.write_dataset(tmp_path / "d", [eps[0], _branch(eps[1], rng), eps[2]], GHOST)
    pipe = jd.BatchPipeline(ds, encoding="eps", chunk=4, batch_size=64)
    b = {k: np.asarray(v) for k, v in pipe.batch(0).items()}
    assert (b["episode_index"] == 1).any() and (b["episode_index"] != 1).any()
    first = np.stack([e["state"][0] for e in eps])
    origin = np.stack([first[0], _branch_origin(ds), first[2]])
    np.testing.assert_array_equal(b["state0"], origin[b["episode_index"]])
    # the model's state is the eps encoding against that s0: rails s_t - s0, normalised
    st = pipe.stats["state"]
    want = b["state_raw"].copy()
    rails = list(GHOST.rail_dims)
    want[:, rails] -= origin[b["episode_index"]][:, rails]
    np.testing.assert_allclose(b["state"], (want - st.mean) / np.maximum(st.std, st.floor),
                               rtol=1e-5, atol=1e-5)


def _branch_origin(ds):
    return np.asarray(ds.meta["episodes"][1]["origin"]["state"], np.float32)
