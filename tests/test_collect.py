"""sims.collect on real MJX (CPU): a tiny dataset the jaxact.datasets validator accepts,
byte-identical for the same seed, with the recorded arrays matching the simulator's own."""

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import sims  # noqa: F401  (sets XLA flags before jax)
import jax

import jaxact.datasets as jd
from jaxact.spec import GHOST
from sims import collect, recipes, world

from conftest import digest  # noqa: E402

KW = dict(episodes=2, environments=("A", "B"), seed=5, batch=4, image_size=16, progress=False)




@pytest.fixture(scope="session")
def two_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("collect")
    a = collect.collect(base / "a", **KW)
    b = collect.collect(base / "b", **KW)
    return a, b


def test_dataset_validates_and_has_the_expected_content(two_runs):
    path = two_runs[0]
    jd.validate_dataset(path)
    ds = jd.open_dataset(path)
    assert ds.num_episodes == 2
    assert ds.spec == GHOST
    assert ds.image_shape == (16, 16)
    c = ds.meta["extra"]["collect"]
    assert c["kept"] == 2 and c["attempts"] >= 2
    assert 0.0 <= c["failure_rate"] < 1.0
    assert c["failure_rate"] == pytest.approx(c["failed"] / c["attempts"])
    # Every attempt counted was scored (no unused remainder of the last batch counted as a
    # failure), and every failure is listed.
    assert sum(c["final_stage_counts"].values()) == c["attempts"]
    assert len(c["failures"]) == c["failed"] == c["attempts"] - c["kept"]
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        m = ds.meta["episodes"][i]["meta"]
        assert m["success"] and m["score"] == 4 and m["split"] == "id"
        assert m["environment"] in ("A", "B") and m["cabinet"] in world.ID_CABINETS
        assert m["level"] in world.ID_LEVELS
        T = len(ep["state"])
        assert T == m["length"] and ep["action"].shape == (T, 10) and ep["ft"].shape == (T, 6)
        # The first state is the layout's rail start (the carriage starts where the layout says).
        np.testing.assert_allclose(ep["state"][0, :2], m["rail_start"], atol=1e-5)
        # state_t is the qpos of the recorded frame in GHOST joint order.
        env = sims.make("bottle_recovery", image_size=None)
        np.testing.assert_allclose(ep["state"], np.asarray(ep["sim"]["qpos"])[:, env.qpos_ids], atol=1e-6)
        for cam in GHOST.cameras:
            img = np.asarray(ep["images"][cam])
            assert img.shape == (T, 16, 16, 3) and img.dtype == np.uint8
            # A real picture, not a blank: many distinct colours in every camera's frames.
            assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20


def test_same_seed_gives_identical_bytes(two_runs):
    a, b = two_runs
    da, db = digest(a), digest(b)
    assert da.keys() == db.keys()
    assert da == db


@pytest.mark.slow
def test_sigkill_during_sims_collect_keeps_the_previous_dataset_and_a_rerun_completes(
        two_runs, tmp_path):
    """`python -m sims.collect --overwrite` over an existing dataset, killed once it is
    compiling (after 4 s of CPU: imports done): the old dataset is untouched and valid, nothing
    is left beside it; a rerun (in this process, whose expert rollout `two_runs` compiled)
    writes over it the same bytes as an undisturbed collection."""
    from test_faults import cpu_seconds, episodes_for

    out = tmp_path / "sim"
    jd.write_dataset(out, episodes_for(0), GHOST)
    before = digest(out)
    p = subprocess.Popen([sys.executable, "-m", "sims.collect", "--out", str(out), "--overwrite",
                          "--episodes", "1", "--batch", "1", "--image-size", "0", "--seed", "5",
                          "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         cwd=Path(__file__).resolve().parents[1])
    try:
        deadline = time.time() + 120
        while cpu_seconds(p.pid) < 4.0 and p.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        assert p.poll() is None, p.stderr.read()
    finally:
        p.kill()
        p.wait()
    assert digest(out) == before and sorted(q.name for q in tmp_path.iterdir()) == ["sim"]
    jd.validate_dataset(out)
    collect.collect(out, overwrite=True, **KW)
    assert digest(out) == digest(two_runs[0])
    assert sorted(q.name for q in tmp_path.iterdir()) == ["sim"]


def test_stored_images_match_a_fresh_render_of_the_stored_state(two_runs):
    ds = jd.open_dataset(two_runs[0])
    ep = ds.episode(0)
    render = jax.jit(collect.render_fn(16))
    t = [0, len(ep["state"]) // 2]
    sim = {"qpos": np.asarray(ep["sim"]["qpos"])[t]}
    sim.update({k: np.repeat(np.asarray(v)[None], len(t), 0) for k, v in ep["sim_episode"].items()})
    imgs = np.asarray(render(sim))
    for i, cam in enumerate(GHOST.cameras):
        np.testing.assert_array_equal(imgs[:, i], np.asarray(ep["images"][cam])[t])


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="environments"):
        collect.collect(tmp_path / "x", episodes=1, environments=("C",), progress=False)
    with pytest.raises(ValueError, match="recipe"):
        recipes.get("nope")
    (tmp_path / "exists").mkdir()
    with pytest.raises(ValueError, match="exists"):
        collect.ensure_dataset("quickstart", out=tmp_path / "exists", progress=False)


def test_episode_keys_and_layouts_are_per_episode_not_per_batch():
    """Episode i's key and layout do not depend on which batch it was rolled in."""
    k_all = np.asarray(collect.episode_keys_for(3, 0, 6))
    k_tail = np.asarray(collect.episode_keys_for(3, 4, 2))
    np.testing.assert_array_equal(k_all[4:], k_tail)
    np.testing.assert_array_equal(k_all[1], np.asarray(collect._episode_key(3, 1)))
    lay_all = collect.sample_layouts(3, 0, 6, ("A", "B"))
    lay_tail = collect.sample_layouts(3, 4, 2, ("A", "B"))
    for a, b in zip(lay_all, lay_tail):
        np.testing.assert_array_equal(np.asarray(a)[4:], np.asarray(b))
    np.testing.assert_array_equal(np.asarray(lay_all.environment), [0, 1, 0, 1, 0, 1])
    assert set(np.asarray(lay_all.level).tolist()) <= set(world.ID_LEVELS)
