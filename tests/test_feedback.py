"""jaxact.feedback on CPU: one real round (probe rollout -> selection -> expert demonstrations
-> append -> training from the checkpoint -> monitor) on a tiny sims.collect dataset.

Shapes are shared with the rest of the suite (a rollout compile costs minutes here): the dataset
is collected like tests/test_collect.py's (batch 4, seed 5, environments A,B; 32x32 images), the
run is trained with conftest's TINY_TRAIN (the tiny_checkpoint configuration: the same train
step), and every policy rollout is tests/test_rollout.py's (4 worlds, chunk:4, 12 control steps).

The round is run three times, as a user whose runs get killed would: (1) `python -m
jaxact.feedback` SIGKILLed while it collects the demonstrations, (2) in-process, interrupted
after the append, before training, (3) in-process to the end. Each test checks one claim on
what these runs left.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxact  # noqa: F401  (XLA flags before jax)
import jaxact.datasets as jd
from jaxact import feedback
from jaxact.config import preset

from conftest import TINY_TRAIN, digest

ROOT = Path(__file__).resolve().parents[1]
COLLECT = dict(episodes=2, environments=("A", "B"), seed=5, batch=4, image_size=32,
               progress=False)
FLAGS = dict(rounds=1, episodes=2, probe_episodes=4, eval_episodes=4, batch=4, expert_batch=4,
             exec="chunk:4", eval_steps=12, progress=False, weights_out=True)




def _argv(cfg_kw: dict) -> list[str]:
    out = []
    for k, v in cfg_kw.items():
        flag = "--" + k.replace("_", "-")
        out += ([flag] if v is True else ["--no-" + k.replace("_", "-")] if v is False
                else [flag, str(v)])
    return out


class Interrupted(Exception):
    pass


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    from jaxact import train
    from sims import collect

    base = tmp_path_factory.mktemp("feedback")
    data = collect.collect(base / "data", **COLLECT)
    run_dir = base / "run"
    result = train.run(preset("quickstart", dataset=str(data), out=str(run_dir), **TINY_TRAIN),
                       log=lambda *a, **k: None)
    assert result.status == "done"
    facts = {"data": data, "run": run_dir, "out": run_dir / "feedback", "v1": digest(data)}

    # (1) the CLI, killed while it rolls the expert at the selected layouts
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "jaxact.feedback", "--run", str(run_dir),
                          *_argv(FLAGS)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in p.stdout:
            lines.append(line)
            if "collecting" in line:
                break
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert any("collecting" in s for s in lines), "".join(lines[-40:])
    facts["killed"] = {"digest": digest(data), "siblings": sorted(q.name for q in base.iterdir()),
                       "round_json": (facts["out"] / "round_01" / "round.json").exists(),
                       "probe_parts": sorted(q.name for q in (facts["out"] / "round_01" / "probe")
                                              .glob("*.npz"))}

    # (2) in-process, interrupted once the round has appended, before it trains
    cfg = feedback.FeedbackConfig(run=str(run_dir), **FLAGS)

    def stop_at_training(msg, *a, **k):
        if "training" in str(msg) and str(msg).startswith("round 1"):
            raise Interrupted(msg)

    with pytest.raises(Interrupted):
        feedback.run(cfg, log=stop_at_training)
    facts["after_append"] = jd.open_dataset(data).version
    # The first process's record of its demonstrations; a draw it failed on every try is
    # written into it here (the tiny expert fails none), which the resumed round must report.
    made = facts["out"] / "round_01" / "demonstrations.json"
    facts["made"] = json.loads(made.read_text())
    made.write_text(json.dumps({**facts["made"], "failed": [0]}))

    # (3) the rerun completes the round
    messages = []
    facts["result"] = feedback.run(cfg, log=lambda m="", *a, **k: messages.append(str(m)))
    facts["messages"] = messages
    facts["cfg"] = cfg
    return facts


def test_a_round_killed_midway_leaves_the_dataset_at_its_previous_version(scenario):
    k = scenario["killed"]
    assert k["digest"] == scenario["v1"]  # not a byte changed, nothing left inside
    assert k["siblings"] == ["data", "run"]  # nothing left beside it
    assert not k["round_json"] and k["probe_parts"] == ["probe_000000-000004.npz"]
    # the round's append is one atomic step: after it, the next version; a rerun never adds twice
    assert scenario["after_append"] == 2
    assert any("already in" in m and "not collected or appended again" in m
               for m in scenario["messages"])
    assert jd.open_dataset(scenario["data"]).version == 2


def test_a_resumed_round_reports_the_expert_failures_of_the_process_that_appended(scenario):
    made, ds = scenario["made"], jd.open_dataset(scenario["data"])
    assert made["made"] == ds.num_episodes - 2 and made["failed"] == [] and made["seconds"] > 0
    rec = json.loads((scenario["out"] / "round_01" / "round.json").read_text())
    cfg = scenario["cfg"]
    probe = np.load(scenario["out"] / "round_01" / "probe" / "probe_000000-000004.npz")
    targets = feedback.select_targets(probe["score"].astype(np.int64),
                                      feedback.cell_names(feedback.probe_layouts(cfg, 1)),
                                      cfg.episodes, cfg.cell_cap, feedback.probe_seed(cfg, 1))
    # the injected draw 0 is reported as its probe layout, a failing one
    assert rec["added"]["expert_failed"] == [int(targets[0])]
    assert probe["score"][targets[0]] < 4


def test_a_round_adds_demonstrations_only_at_failing_layouts(scenario):
    ds = jd.validate_dataset(scenario["data"])
    out = scenario["out"]
    probe = np.load(out / "round_01" / "probe" / "probe_000000-000004.npz")
    layouts = feedback.probe_layouts(scenario["cfg"], 1)
    new = list(range(2, ds.num_episodes))
    assert new, "the round added no episode"
    for i in new:
        fb = ds.episode_meta(i)["feedback"]
        j = fb["probe_index"]
        assert fb["round"] == 1 and fb["strategy"] == "expert" and fb["run"] == str(out)
        assert fb["policy_score"] == int(probe["score"][j]) < 4  # a failing layout
        assert fb["probe_seed"] == feedback.probe_seed(scenario["cfg"], 1)
        assert fb["policy"].endswith("checkpoints/2")
        # the demonstration starts exactly where the probe did: its layout and rail offsets
        ep = ds.episode(i)
        for f in ("environment", "cabinet", "level", "bottle_type", "bottle_pos", "bottle_yaw",
                  "rail_start"):
            np.testing.assert_array_equal(np.asarray(ep["sim_episode"]["layout_" + f]),
                                          np.asarray(getattr(layouts, f))[j], err_msg=f)
        np.testing.assert_allclose(ep["state"][0, :2], np.asarray(layouts.rail_start)[j],
                                   atol=1e-5)
        assert ds.episode_meta(i)["score"] == 4  # only the expert's successes are kept


def test_the_dataset_stays_valid_and_versioned(scenario):
    ds = jd.validate_dataset(scenario["data"])
    assert ds.version == 2 and ds.num_episodes > 2
    old = jd.validate_dataset(scenario["data"], version=1)  # the old version still opens
    assert old.num_episodes == 2 and old.meta["source"] == ds.meta["source"] == "sims.collect"
    for i in range(2):
        np.testing.assert_array_equal(old.episode(i)["action"], ds.episode(i)["action"])
        assert "feedback" not in ds.episode_meta(i)


def test_the_round_trains_from_the_checkpoint_on_the_new_version(scenario):
    from jaxact import checkpoint

    rec = json.loads((scenario["out"] / "round_01" / "round.json").read_text())
    _, meta = checkpoint.load(scenario["out"] / "round_01" / "train")
    _, base = checkpoint.load(scenario["run"])
    assert meta["init_from"]["path"] == rec["init_from"] == str(scenario["run"] / "checkpoints" / "2")
    assert meta["step"] == TINY_TRAIN["steps"] == rec["schedule"]["steps"]
    d, b = meta["data"]["dataset"], base["data"]["dataset"]
    assert d["version"] == 2 and b["version"] == 1
    added = rec["added"]["episode_ids"]
    assert added and d["episodes"] == sorted(b["episodes"] + added)  # new ones train
    assert d["split"]["val_episodes"] == b["split"]["val_episodes"]  # old ones keep their side
    assert meta["data"]["stats"] != base["data"]["stats"]  # recomputed over the grown split
    assert any("statistics recomputed" in m for m in scenario["messages"])
    # Had the checkpoint's split not applied, a fresh one would cover the 2 old episodes only.
    assert meta["config"]["split_base"] == 2 == min(added)
    # --weights-out: the round's last step as a weights file, written before the monitor ran
    w = feedback.read_meta(str(scenario["out"] / "round_01" / "weights.npz"))
    assert w["step"] == meta["step"] and w["weights_file"]["dtype"] == "bfloat16"
    assert w["data"]["dataset"]["episodes"] == d["episodes"]
    said = scenario["messages"]
    wrote = next(i for i, m in enumerate(said) if m.startswith("round 1: wrote"))
    assert wrote < next(i for i, m in enumerate(said) if m.startswith("round 1: monitoring"))


def test_each_round_logs_scores_with_intervals_and_the_spread(scenario):
    out = scenario["out"]
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in lines] == [0, 1]
    for r in lines:
        for split in ("id", "ood"):
            for k in ("score", "success"):
                e = r[split][k]
                assert e["n"] == 4 and e["lo"] <= e["value"] <= e["hi"]
    a = lines[1]["added"]
    assert a["added"] == len(a["episode_ids"]) == sum(a["cells"].values()) > 0
    assert a["n_cells"] == len(a["cells"]) and 0 < a["max_cell_share"] <= 1
    assert lines[1]["probe"]["episodes"] == 4 and lines[1]["probe"]["failures"] == 4
    assert list((out / "tb").glob("events.out.tfevents.*"))
    assert (out / "feedback.png").stat().st_size > 5000
    saved = json.loads((out / "config.json").read_text())
    assert saved["resolved"]["steps_per_round"] == TINY_TRAIN["steps"]
    assert saved["resolved"]["base_checkpoint"].endswith("checkpoints/2")
    assert scenario["result"].rounds_done == 1 and scenario["result"].exit_code == 0
    # a finished round is not redone; another config for the same directory is refused
    again = feedback.run(scenario["cfg"], log=lambda *a, **k: None)
    assert again.rounds_done == 1 and jd.open_dataset(scenario["data"]).version == 2
    with pytest.raises(ValueError, match="another config .*episodes: saved 2, given 3"):
        feedback.run(feedback.FeedbackConfig(**{**scenario["cfg"].to_dict(), "episodes": 3}))


# ------------------------------------------------------------------ no simulator needed

def test_a_weights_file_is_a_run_to_start_from(scenario, tmp_path):
    """What a GPU job brings back (python -m jaxact.checkpoint weights) starts a feedback run as
    the run's newest checkpoint would: the same schedule, chunk and dataset record, round 0 the
    file itself; its mistakes are refused before anything is written."""
    import dataclasses

    from jaxact import checkpoint

    weights = tmp_path / "w.npz"
    checkpoint.save_weights(scenario["run"], weights)
    cfg = feedback.FeedbackConfig(run=str(weights), dataset=str(scenario["data"]), **FLAGS)
    feedback._check_before_writing(cfg)
    assert feedback.default_out(str(weights)) == tmp_path / "w_feedback"
    res = feedback._resolve(cfg, tmp_path / "w_feedback")
    assert res["base_checkpoint"] == str(weights.absolute())
    assert res["dataset"] == str(Path(scenario["data"]).absolute())
    from_run = feedback._resolve(feedback.FeedbackConfig(run=str(scenario["run"]), **FLAGS),
                                 tmp_path / "run_feedback")
    schedule = ("steps_per_round", "round_lr", "round_warmup", "round_decay_steps", "lr_end")
    assert {k: res[k] for k in schedule} == {k: from_run[k] for k in schedule}
    ck = feedback.read_meta(from_run["base_checkpoint"])
    meta = feedback.read_meta(str(weights))
    assert meta["act_config"] == ck["act_config"] and meta["step"] == ck["step"]
    assert meta["data"]["dataset"]["episodes"] == ck["data"]["dataset"]["episodes"]  # the split
    # the new episodes' provenance names the file and its step (not a step parsed from a name)
    rows = feedback.provenance_records("r", 1, "expert", 7, np.array([1]), str(weights),
                                       np.array([4, 2]), np.array(["a", "b"]))
    assert rows == [{"run": "r", "round": 1, "strategy": "expert", "probe_seed": 7,
                     "probe_index": 1, "policy": str(weights), "policy_step": ck["step"],
                     "policy_score": 2, "cell": "b"}]
    assert feedback.provenance_records("r", 1, "uniform", 7, np.array([0]),
                                       from_run["base_checkpoint"], None,
                                       np.array(["a"]))[0]["policy_step"] == ck["step"]
    with pytest.raises(ValueError, match=r"--exec chunk:99 for .*w\.npz"):
        feedback._check_before_writing(dataclasses.replace(cfg, exec="chunk:99"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"bad\.npz: not a weights file"):
        feedback._resolve(dataclasses.replace(cfg, run=str(bad)), tmp_path / "bad_feedback")
    assert not (tmp_path / "w_feedback").exists() and not (tmp_path / "bad_feedback").exists()


def test_monitor_only_runs_round_0_without_the_dataset_and_the_run_reuses_it(scenario,
                                                                             tmp_path):
    """--monitor-only (beside a GPU's collection): round 0's monitor from the weights alone, no
    dataset and no config.json; the run on the same flags then rolls no episode of round 0, and
    its record is the scenario's round 0 (the same checkpoint and layouts)."""
    import dataclasses

    out = tmp_path / "fb"
    cfg = feedback.FeedbackConfig(run=str(scenario["run"]), out=str(out),
                                  dataset=str(tmp_path / "not_yet_collected"), **FLAGS)
    feedback.run(dataclasses.replace(cfg, monitor_only=True), log=lambda *a, **k: None)
    assert (out / "round_00" / "monitor" / "eval.json").exists()
    assert not (out / "config.json").exists() and not (out / "round_00" / "round.json").exists()
    messages = []
    feedback.run(dataclasses.replace(cfg, rounds=0, dataset=str(scenario["data"])),
                 log=lambda m="", *a, **k: messages.append(str(m)))
    assert not any("compiling the rollout" in m for m in messages), messages
    got = json.loads((out / "round_00" / "round.json").read_text())
    want = json.loads((scenario["out"] / "round_00" / "round.json").read_text())
    assert {k: got[k] for k in ("id", "ood", "total")} == {k: want[k] for k in ("id", "ood", "total")}


def test_a_round_0_made_with_other_monitor_settings_is_monitored_again(scenario, tmp_path):
    """A round 0 copied in from elsewhere (an earlier arm's record, as feedback_job.sh's
    FB_ROUND0 does) stands only where its monitor had this run's settings and its policy is
    this run's starting one; with another monitor seed it is rerun on that seed's layouts and
    its record rewritten, once; a record of another policy is made again."""
    import dataclasses
    import shutil

    import sims
    from jaxact import evaluate

    def copied_round_0(name):
        shutil.copytree(scenario["out"] / "round_00", tmp_path / name / "round_00")
        return tmp_path / name

    def run(c):
        said = []
        feedback.run(c, log=lambda m="", *a, **k: said.append(str(m)))
        return said

    cfg = feedback.FeedbackConfig(run=str(scenario["run"]), out=str(copied_round_0("same")),
                                  dataset=str(scenario["data"]), **{**FLAGS, "rounds": 0})
    other = dataclasses.replace(cfg, monitor_seed=cfg.monitor_seed + 1,
                                out=str(copied_round_0("other")))
    r0 = Path(other.out) / "round_00"
    want = json.loads((r0 / "round.json").read_text())
    assert feedback.monitor_differs(want, r0, dataclasses.replace(cfg, batch=2)) == []
    assert feedback.monitor_differs(want, r0, other) == ["--monitor-seed"]

    # a record older than its copy of the settings: monitor/config.json decides
    old_record = Path(cfg.out) / "round_00" / "round.json"
    rec = json.loads(old_record.read_text())
    old_record.write_text(json.dumps({k: v for k, v in rec.items() if k != "monitor_config"}))
    said = run(cfg)
    assert not any("again" in m or "monitoring" in m for m in said), said
    said = run(other)
    assert any("other settings (--monitor-seed)" in m and "again" in m for m in said), said
    assert not any("again" in m for m in run(other))  # rerun once, then it stands
    got = json.loads((r0 / "round.json").read_text())
    assert got["monitor_config"]["seed"] == other.monitor_seed
    assert {k: got[k] for k in ("policy", "dataset_version")} == \
        {k: want[k] for k in ("policy", "dataset_version")}
    # the record holds the rerun's results, on the other seed's layouts (drawn here by evaluate)
    doc = json.loads((r0 / "monitor" / "eval.json").read_text())
    summ = next(iter(doc["summaries"].values()))
    for split in ("id", "ood"):
        assert got[split]["success"] == {k: summ[split]["success"][k]
                                         for k in ("value", "lo", "hi", "n")}
    env = sims.make("bottle_recovery", image_size=None)
    drawn = evaluate.layout_sets(env, evaluate.EvalConfig(
        episodes=cfg.eval_episodes, environment="B", seed=other.monitor_seed))
    before = json.loads((scenario["out"] / "round_00" / "monitor" / "eval.json").read_text())
    for split in ("id", "ood"):
        np.testing.assert_allclose(doc["layouts"][split]["bottle_pos"],
                                   np.asarray(drawn[split].bottle_pos), atol=1e-6)
        assert not np.allclose(doc["layouts"][split]["bottle_pos"],
                               before["layouts"][split]["bottle_pos"])

    # a rerun cut midway (evaluate has rewritten monitor/config.json) is rerun again, also
    # for a record older than its copy of the settings
    cut = dataclasses.replace(other, out=str(copied_round_0("cut")))
    cut_record = Path(cut.out) / "round_00" / "round.json"
    rec = json.loads(cut_record.read_text())
    cut_record.write_text(json.dumps({k: v for k, v in rec.items() if k != "monitor_config"}))
    seen = []

    def stop_inside_the_rerun(m="", *a, **k):
        seen.append(str(m))
        if any("again" in x for x in seen[:-1]):
            raise Interrupted(m)
    with pytest.raises(Interrupted):
        feedback.run(cut, log=stop_inside_the_rerun)
    assert json.loads((Path(cut.out) / "round_00" / "monitor" / "config.json").read_text())[
        "seed"] == cut.monitor_seed
    assert any("again" in m for m in run(cut))

    # a round 0 of another policy is not this run's round 0
    foreign = copied_round_0("foreign") / "round_00"
    rec = json.loads((foreign / "round.json").read_text())
    elsewhere = str(scenario["out"] / "round_01" / "weights.npz")
    (foreign / "round.json").write_text(json.dumps({**rec, "policy": elsewhere}))
    said = run(dataclasses.replace(cfg, out=str(foreign.parent)))
    assert any("is of another policy" in m and "made again" in m for m in said), said
    assert json.loads((foreign / "round.json").read_text())["policy"] == want["policy"]


def test_a_round_of_no_episodes_trains_on_the_data_as_it_is(scenario, tmp_path):
    """--episodes 0 (the control of a round's training alone, issue 16): nothing is rolled or
    appended, and the round still trains its steps from the previous policy and monitors."""
    import dataclasses
    import shutil

    out = tmp_path / "none"
    shutil.copytree(scenario["out"] / "round_00", out / "round_00")
    before = digest(scenario["data"])
    cfg = feedback.FeedbackConfig(run=str(scenario["run"]), out=str(out), strategy="uniform",
                                  dataset=str(scenario["data"]), train_seed=7,
                                  **{**FLAGS, "episodes": 0})
    messages = []
    result = feedback.run(cfg, log=lambda m="", *a, **k: messages.append(str(m)))
    assert result.exit_code == 0 and result.rounds_done == 1
    assert digest(scenario["data"]) == before  # not a byte changed
    rec = json.loads((out / "round_01" / "round.json").read_text())
    assert rec["added"]["added"] == 0 and rec["dataset_version"] == rec["dataset_version_before"]
    assert any("--episodes 0: no demonstrations added" in m for m in messages), messages
    assert not any("collecting" in m or "probing" in m for m in messages), messages
    assert rec["policy"].endswith(f"checkpoints/{TINY_TRAIN['steps']}")
    assert rec["init_from"] == json.loads((out / "round_00" / "round.json").read_text())["policy"]
    assert (out / "round_01" / "monitor" / "eval.json").exists()
    # --train-seed: the round's training ran on seed 7, and another seed trains otherwise
    assert rec["schedule"]["seed"] == 7
    assert json.loads((out / "round_01" / "train" / "config.json").read_text())["seed"] == 7
    again = out.with_name("none_seed0")
    shutil.copytree(scenario["out"] / "round_00", again / "round_00")
    feedback.run(dataclasses.replace(cfg, out=str(again), train_seed=-1), log=lambda *a, **k: None)
    run_seed = json.loads((scenario["run"] / "config.json").read_text())["seed"]
    assert json.loads((again / "round_01" / "round.json").read_text())["schedule"]["seed"] == run_seed

    def losses(d):
        return [json.loads(line)["loss"] for line in
                (d / "round_01" / "train" / "metrics.jsonl").read_text().splitlines()]
    assert losses(out) != losses(again)


def test_selection_weights_failures_by_how_badly_and_caps_each_cell():
    scores = np.array([4, 0, 2, 3, 4, 4])
    cells = np.array(["a", "b", "c", "d", "a", "b"])
    counts = np.zeros(6)
    for seed in range(3000):
        counts[feedback.select_targets(scores, cells, 1, seed=seed)] += 1
    assert counts[[0, 4, 5]].sum() == 0  # never a layout the policy solved
    share = counts[[1, 2, 3]] / counts.sum()
    np.testing.assert_allclose(share, np.array([4, 2, 1]) / 7, atol=0.03)  # weight 4 - score
    # ten failures in one cell, one in another: the cell cap spreads the 8 new episodes
    scores = np.zeros(11, int)
    cells = np.array(["busy"] * 10 + ["rare"])
    got = feedback.select_targets(scores, cells, 8, cell_cap=0.25, seed=0)
    assert len(got) == 8 and np.sum(cells[got] == "busy") == 4 and np.sum(got == 10) == 4
    np.testing.assert_array_equal(got, feedback.select_targets(scores, cells, 8, 0.25, seed=0))
    assert feedback.select_targets(np.full(5, 4), np.arange(5), 8).size == 0  # nothing failed
    # as many distinct layouts as there are failures to cover before any repeats
    for seed in range(20):
        got = feedback.select_targets(np.r_[np.zeros(15, int), 3], np.arange(16), 8, seed=seed)
        assert len(set(got.tolist())) == 8
    u = feedback.uniform_targets(5, 7, seed=1)
    assert len(u) == 7 and sorted(u[:5]) == list(range(5))


def test_dagger_branch_points_and_their_assignment():
    assert feedback.branch_points(500, 4) == (100, 200, 300, 400)
    assert feedback.branch_points(3, 4) == (1, 2)  # never step 0 or the end; no repeats
    usable = {0: np.array([True, False, True, True]), 5: np.zeros(4, bool),
              7: np.array([False, False, False, True])}
    # a layout's draws take its usable points in a seeded order, each once before any repeats;
    # none usable -> None
    got = feedback.assign_branches(np.array([0, 0, 5, 7, 0, 7, 0]), usable, seed=3)
    assert got[2] is None and got[3] == got[5] == 3
    assert sorted(got[i] for i in (0, 1, 4)) == [0, 2, 3] and got[6] == got[0]
    assert got == feedback.assign_branches(np.array([0, 0, 5, 7, 0, 7, 0]), usable, seed=3)
    firsts = {feedback.assign_branches(np.array([0]), usable, seed=s)[0] for s in range(40)}
    assert firsts == {0, 2, 3}  # a single draw can land anywhere in the episode


def test_probe_layouts_are_the_training_distribution_not_the_benchmark():
    import sims
    from jaxact import evaluate
    from sims import world

    env = sims.make("bottle_recovery", image_size=None)
    cfg = feedback.FeedbackConfig(probe_episodes=64)
    probe = [feedback.probe_layouts(cfg, r) for r in (1, 2)]
    bench = evaluate.layout_sets(env, evaluate.EvalConfig(episodes=64, seed=0))
    monitor = evaluate.layout_sets(env, evaluate.EvalConfig(episodes=64, seed=cfg.monitor_seed))
    for p in probe:
        assert set(np.asarray(p.environment).tolist()) == {0, 1}  # A and B, as trained
        assert set(np.asarray(p.level).tolist()) <= set(world.ID_LEVELS)
        others = [np.asarray(s.bottle_pos) for s in (*bench.values(), *monitor.values(), probe[0]
                                                      if p is probe[1] else probe[1])]
        pos = np.asarray(p.bottle_pos)
        for o in others:
            assert not np.any(np.all(np.isclose(pos[:, None], o[None], atol=1e-6), -1))


def test_cli_refuses_bad_flags_in_one_line(capsys, tmp_path):
    assert feedback.main(["--run", str(tmp_path), "--strategy", "dagger", "--dagger-points",
                          "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--dagger-points must be >= 1" in err[0]
    assert feedback.main(["--run", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run directory" in err[0]
    assert feedback.main(["--run", str(tmp_path), "--cell-cap", "0"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    from jaxact.config import parse_args

    assert parse_args(["--feedback-rounds", "2"]).feedback_rounds == 2
