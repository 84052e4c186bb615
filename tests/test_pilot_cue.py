"""benchmarks/pilot_cue.py: the capless world differs from the drawn one only in the cap's
colour; the neck-direction split and the paired counts against a direct computation."""

import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import pilot_cue  # noqa: E402

import sims  # noqa: E402


def test_capless_recolours_the_cap_alone():
    env = sims.make("bottle_recovery", image_size=None)
    before = {k: np.asarray(v) for k, v in env._tables.items()}
    bare = pilot_cue.capless(env)
    after = {k: np.asarray(v) for k, v in bare._tables.items()}
    assert bare is not env and before.keys() == after.keys()
    for k in before:
        np.testing.assert_array_equal(np.asarray(env._tables[k]), before[k], err_msg=k)  # untouched
        if k != "geom_rgba":
            np.testing.assert_array_equal(before[k], after[k], err_msg=k)
    cap = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "bottle_cap_vis")
    body = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "bottle_body_vis")
    changed = np.argwhere((before["geom_rgba"] != after["geom_rgba"]).any(-1))
    assert set(changed[:, 1].tolist()) == {cap}  # every variant's cap, nothing else
    np.testing.assert_array_equal(after["geom_rgba"][:, cap], before["geom_rgba"][:, body])
    assert (before["geom_rgba"][:, cap] != before["geom_rgba"][:, body]).any(-1).all()


def test_capless_after_a_compiled_program_of_the_drawn_env_still_changes_the_pixels():
    """The 2026-12-25 fault: programs are built once per env and close over its tables (as
    `jaxact.rollout._build` is, an lru_cache keyed by the env), so the capless world has to be
    another env, not the drawn one recoloured after its program was built."""
    import functools

    import jax

    @functools.lru_cache(maxsize=None)
    def first_frames(env):
        return jax.jit(jax.vmap(lambda k, l: env.render_qpos(env.reset(k, l).data.qpos, l,
                                                             image_size=32)))

    env = sims.make("bottle_recovery", image_size=None)
    lay, keys = pilot_cue.first_id_layouts(env, 2)
    drawn = np.asarray(first_frames(env)(keys, lay))
    bare = np.asarray(first_frames(pilot_cue.capless(env))(keys, lay))
    assert (drawn != bare).any(axis=-1).sum() > 0  # the cap's pixels changed
    np.testing.assert_array_equal(np.asarray(first_frames(env)(keys, lay)), drawn)


def test_summary_splits_by_neck_and_pairs_by_layout():
    rng = np.random.default_rng(0)
    n = 300
    yaw = rng.uniform(-0.5, 0.5, n) + np.pi * rng.integers(0, 2, n)
    cap, capless = rng.choice([0, 1, 4], n), rng.choice([0, 1, 4], n)
    rows = pilot_cue.summarize({"score": cap, "bottle_yaw": yaw},
                               {"score": capless, "bottle_yaw": yaw})
    minus_x = np.array([np.real(np.exp(1j * y)) < 0 for y in yaw])  # the heading's x, another way
    r = rows["neck -X"]
    assert r["layouts"] == minus_x.sum() and rows["neck +X"]["layouts"] == n - minus_x.sum()
    a, b = cap[minus_x] == 4, capless[minus_x] == 4
    assert r["mcnemar_capless_vs_cap"]["a_only"] == int(np.sum(b & ~a))
    assert r["mcnemar_capless_vs_cap"]["b_only"] == int(np.sum(a & ~b))
    assert abs(r["capless_minus_cap"]["value"] - (b.mean() - a.mean())) < 1e-12
    assert rows["all"]["layouts"] == n


def test_missing_weights_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        pilot_cue.main(["--weights", str(tmp_path / "none.npz")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "no such file" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("argv,words", [(["--cap-pixels", "64,x"], "--cap-pixels"),
                                        (["--cap-pixels", "4"], ">= 8"),
                                        ([], "--weights")])
def test_bad_arguments_are_one_line_errors(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        pilot_cue.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1


def _run_doc(rng, yaw):
    n = len(yaw)
    return {"score_with_cap": rng.choice([0, 1, 4], n).tolist(),
            "score_capless": rng.choice([0, 2, 4], n).tolist(), "bottle_yaw": list(yaw)}


def test_compare_pairs_two_runs_by_layout_and_refuses_other_layouts(tmp_path, capsys):
    import json

    rng = np.random.default_rng(1)
    yaw = rng.uniform(-np.pi, np.pi, 200)
    a, b = _run_doc(rng, yaw), _run_doc(rng, yaw)
    rows = pilot_cue.compare(a, b)
    plus = np.array([np.real(np.exp(1j * y)) >= 0 for y in yaw])  # the heading's x, another way
    for name, m in (("all", np.ones(200, bool)), ("neck +X", plus), ("neck -X", ~plus)):
        for key, label in (("score_with_cap", "with_cap"), ("score_capless", "capless")):
            r = rows[name][label]
            assert r["layouts"] == m.sum()
            sa, sb = np.asarray(a[key])[m] == 4, np.asarray(b[key])[m] == 4
            assert abs(r["success_difference"]["value"] - (sa.mean() - sb.mean())) < 1e-12
            assert r["mcnemar"]["a_only"] == int(np.sum(sa & ~sb))
            assert r["mcnemar"]["b_only"] == int(np.sum(sb & ~sa))
    # the CLI: the same rows written; another set of layouts is a one-line error
    fa, fb, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "cmp.json"
    fa.write_text(json.dumps(a))
    fb.write_text(json.dumps(b))
    assert pilot_cue.main(["--compare", str(fa), str(fb), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["rows"]["neck -X"]["capless"]["layouts"] == int((~plus).sum())
    capsys.readouterr()
    fb.write_text(json.dumps({**b, "bottle_yaw": list(yaw + 0.1)}))
    with pytest.raises(SystemExit) as e:
        pilot_cue.main(["--compare", str(fa), str(fb)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "not the same layouts" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("content,words", [(None, "no such file"), ("{", "not JSON"),
                                           ('{"rows": {}}', "score_with_cap")])
def test_compare_bad_files_are_one_line_errors(tmp_path, capsys, content, words):
    bad, good = tmp_path / "bad.json", tmp_path / "good.json"
    if content is not None:
        bad.write_text(content)
    good.write_text('{"score_with_cap": [4], "score_capless": [0], "bottle_yaw": [0.0]}')
    with pytest.raises(SystemExit) as e:
        pilot_cue.main(["--compare", str(bad), str(good)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert words in err and str(bad) in err and len(err.splitlines()) == 1
