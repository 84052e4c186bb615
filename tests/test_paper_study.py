"""benchmarks/paper_study.py's report on synthetic stage results: pooling over seeds against
a direct computation, the ablation arm beside the encodings, the paper's figures beside ours."""

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import paper_study as ps  # noqa: E402
from conftest import refused_by  # noqa: E402


def _split_row(scores: np.ndarray) -> dict:
    succ = float(np.mean(scores == 4))
    arm_clamped = scores < 2  # a synthetic rule, so the pooled share can be computed directly
    return {"episodes": int(scores.size), "score": {"value": float(scores.mean())},
            "score_sd": float(scores.std(ddof=1)),
            "success": {"value": succ, "lo": max(0.0, succ - 0.1), "hi": min(1.0, succ + 0.1)},
            "histogram": [int(np.sum(scores == k)) for k in range(5)],
            "arm_clamp_episodes": {"value": float(np.mean(arm_clamped))},
            "clamp_episodes": {"value": float(np.mean(scores < 4))},
            "link_contact_episodes": {"value": float(np.mean(scores == 0))}}


SWEEP_DX, SWEEP_DZ, SWEEP_SCENES = (-0.2, 0.0, 0.2), (-0.08, 0.08), 4


def _sweep(rng, p_far: float) -> dict:
    """A stage's sweep row: evaluate's order (dx-major, then dz, then scene); success always at
    dx = 0, with probability p_far elsewhere."""
    dxdz = [[dx, dz] for dx in SWEEP_DX for dz in SWEEP_DZ for _ in range(SWEEP_SCENES)]
    success = [dx == 0.0 or bool(rng.random() < p_far) for dx, _ in dxdz]
    return {"dxdz": dxdz, "success": success, "score": [4 if s else 1 for s in success],
            "scene": [i % SWEEP_SCENES for i in range(len(dxdz))]}


def _stage(out: Path, encoding: str, seed: int, variant: str, scores: dict,
           sweep: dict | None = None) -> None:
    name = f"{ps.arm_name(encoding, variant)}_s{seed}"
    doc = {"encoding": encoding, "seed": seed, "variant": variant,
           "checkpoint": {"step": 100}, "args": {"final_split": "all"},
           # the fit probe (--fit-probe) at the last step, listed first: never the final row
           "evals": [{"step": 100, "rc": 0, "split": "train", "exec": "chunk:10",
                      "policy": {sp: _split_row(np.full(8, 4)) for sp in ("train", "total")}},
                     {"step": 100, "rc": 0, "split": "all", "exec": "chunk:10",
                      "policy": {sp: _split_row(v) for sp, v in scores.items()},
                      **({"sweep": sweep} if sweep else {})},
                     {"step": 50, "rc": 0, "split": "id", "exec": "chunk:10",
                      "policy": {"id": _split_row(scores["id"][:10])}}]}
    (out / name).mkdir(parents=True)
    (out / name / "stage.json").write_text(json.dumps(doc))


def test_report_pools_seeds_and_lists_the_ablation_arm(tmp_path):
    rng = np.random.default_rng(0)
    draws, sweeps = {}, {}
    for arm, variant, p in (("eps", "", 0.6), ("eps", "s0noise0.05", 0.4), ("abs", "", 0.2)):
        for seed in range(3):
            sc = {sp: np.where(rng.random(50) < p, 4, rng.integers(0, 4, 50)) for sp in ("id", "ood")}
            sc["total"] = np.concatenate([sc["id"], sc["ood"]])
            draws.setdefault(ps.arm_name(arm, variant), []).append(sc)
            sweep = _sweep(rng, p) if variant == "" else None  # the ablation arm has none
            if sweep:
                sweeps.setdefault(arm, []).append(sweep)
            _stage(tmp_path, arm, seed, variant, sc, sweep)
    res = ps.collect_results(tmp_path)
    assert ps._arms(res) == ["abs", "eps", "eps+s0noise0.05"]
    for arm, runs in draws.items():
        for split in ("id", "ood", "total"):
            pooled = np.concatenate([r[split] for r in runs])
            got = res[arm][split]
            assert got["episodes"] == pooled.size
            assert got["score_mean"] == pytest.approx(pooled.mean())
            assert got["score_sd"] == pytest.approx(pooled.std(ddof=1))
            assert got["success"] == pytest.approx(np.mean(pooled == 4))
            assert got["histogram"] == [int(np.sum(pooled == k)) for k in range(5)]
            assert got["arm_clamped"] == pytest.approx(np.mean(pooled < 2))
            assert got["clamped"] == pytest.approx(np.mean(pooled < 4))
            assert got["shelf_contact"] == pytest.approx(np.mean(pooled == 0))
            mean, lo, hi = got["success_seeds"]
            assert lo < mean < hi and mean == pytest.approx(np.mean([np.mean(r[split] == 4)
                                                                     for r in runs]))
    text = ps.format_report(res)
    assert "eps+s0noise0.05 (sim) | eps+s0noise0.05 (paper)" in text
    assert "3.30 +- 0.80" in text.split("Table II")[0]  # the paper's Eps/Eps ID score beside ours
    assert "| - |" in text  # no paper figure for the ablation arm
    abs_id = res["abs"]["id"]
    assert (f"| abs | id | {'/'.join(map(str, abs_id['histogram']))} | "
            f"{100 * abs_id['arm_clamped']:.1f}% |") in text
    # the sweep: pooled over dz and seeds, against a direct count
    for arm, runs in sweeps.items():
        dx = np.concatenate([np.asarray(r["dxdz"])[:, 0] for r in runs])
        ok = np.concatenate([r["success"] for r in runs])
        for v in SWEEP_DX:
            cell = res[arm]["sweep"]["dx"][v]
            assert cell["value"] == pytest.approx(ok[dx == v].mean())
            assert cell["n"] == len(runs) * len(SWEEP_DZ) * SWEEP_SCENES
            assert cell["clusters"] == SWEEP_SCENES  # a scene repeats over offsets and seeds
        assert res[arm]["sweep"]["dx"][0.0]["value"] == 1.0
    assert "sweep" not in res["eps+s0noise0.05"]
    assert "| dx (X rail, cm) | abs | eps |" in text and "| +0 | 100.0% [100.0%, 100.0%] (n=24)" in text
    assert ps.report(type("A", (), {"out": str(tmp_path), "exec": None})()) == 0
    assert (tmp_path / "report.md").exists() and (tmp_path / "scores.png").exists()
    assert (tmp_path / "sweep.png").exists() and "sweep.png" in (tmp_path / "report.md").read_text()


def test_device_deps_names_a_missing_core_dependency(tmp_path, monkeypatch):
    """benchmarks/device_deps.py: every core dependency is importable in the test venv; one
    that is not (by module: mujoco-mjx is `mujoco.mjx`) is named."""
    import device_deps

    assert device_deps.missing() == []
    (tmp_path / "pyproject.toml").write_text(
        '[project]\ndependencies = ["numpy>=1.26,<3", "mujoco-mjx>=3.3", '
        '"surely-not-installed-pkg>=1 ; python_version >= \'3.9\'"]\n')
    monkeypatch.setattr(device_deps, "ROOT", tmp_path)
    assert device_deps.missing() == ["surely-not-installed-pkg"]


def test_an_evaluation_past_the_deadline_is_stopped_and_its_code_kept_otherwise(tmp_path):
    """A stage under --deadline-s stops a still-running evaluation (SIGTERM; SIGKILL if it
    ignores that) instead of being killed by the job's timeout with its results unwritten."""
    import os
    import time

    with open(tmp_path / "ok.log", "w") as log:
        assert ps.run_until([sys.executable, "-c", "import sys; sys.exit(3)"], log, 60) == 3
    stubborn = ("import os, signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                "print(os.getpid(), flush=True); time.sleep(120)")
    t0 = time.time()
    with open(tmp_path / "cut.log", "w") as log:
        assert ps.run_until([sys.executable, "-c", stubborn], log, 2) is None
    assert time.time() - t0 < 30  # 2 s, then 10 s of grace before SIGKILL
    pid = int((tmp_path / "cut.log").read_text().split()[0])
    with pytest.raises(ProcessLookupError):  # killed and reaped: no such process any more
        os.kill(pid, 0)


def test_run_stages_spreads_stages_over_devices_and_keeps_going_past_a_failure():
    """`run --devices 0,1`: two stages at a time, each stage's subprocesses see only its own
    accelerator, a failing or raising stage is reported and does not stop the others."""
    running, peak, seen, lock = set(), [0], {}, threading.Lock()

    def fake_stage(sa):  # the scheduler's contract with a stage: args in, 0 when it finished
        with lock:
            running.add(sa.name)
            peak[0] = max(peak[0], len(running))
        out = subprocess.run([sys.executable, "-c",
                              "import os; print(os.environ['CUDA_VISIBLE_DEVICES'])"],
                             env=ps._env(), capture_output=True, text=True, check=True)
        time.sleep(0.3)
        with lock:
            running.discard(sa.name)
            seen[sa.name] = out.stdout.strip()
        if sa.name == "raises":
            raise RuntimeError("boom")
        return 1 if sa.name == "fails" else 0

    names = ["a", "fails", "b", "raises", "c"]
    stages = [(n, argparse.Namespace(name=n)) for n in names]
    failed = ps.run_stages(stages, ["0", "1"], run_stage=fake_stage)
    assert failed == ["fails", "raises"]  # in the order given
    assert sorted(seen) == sorted(names) and set(seen.values()) == {"0", "1"}
    assert peak[0] == 2
    # the calling thread's own subprocesses are left as they were
    assert ps._env().get("CUDA_VISIBLE_DEVICES") == os.environ.get("CUDA_VISIBLE_DEVICES")


def test_devices_flag_is_checked_and_the_pilot_recipe_reaches_the_trainer(tmp_path):
    with pytest.raises(ValueError, match="--devices"):
        ps._parse_devices("0,gpu1")
    assert ps._parse_devices("0, 0,3") == ["0", "0", "3"]
    p = argparse.ArgumentParser()
    ps._add_stage_flags(p)
    a = p.parse_args(["--train-arg=--lr=1e-4"])
    a.encoding, a.seed = "eps", 0
    cmd = ps._train_cmd(a, tmp_path / "train")
    assert cmd[cmd.index("--batch-size") + 1] == "512" and "--lr-end=2e-05" in cmd
    assert cmd.index("--lr=0.0002") < cmd.index("--lr=1e-4")  # --train-arg comes last: it wins
    assert a.final_exec == ["chunk:50"] and a.steps == 20000


@pytest.mark.parametrize("flags, match", [
    (["--devices", "0,gpu1"], "--devices '0,gpu1': expected accelerator indices"),
    (["--encodings", "eps,absx"], r"--encodings: unknown \['absx'\]"),
])
def test_a_refused_run_collects_nothing(tmp_path, capsys, flags, match):
    data, out = tmp_path / "data", tmp_path / "out"
    assert ps.main(["run", *flags, "--dataset", str(data), "--out", str(out), "--demos", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err)
    assert not data.exists() and not out.exists()


def test_run_reuses_a_dataset_only_if_it_is_the_recipes(tmp_path, capsys):
    """data/study left by another recipe is refused (one line, nothing written), never trained
    on with its frames resized; the defaults are the recipe that passed the pilot's gate."""
    import jaxact.datasets as jd
    from jaxact.datasets.synthetic import make_episodes
    from jaxact.spec import GHOST

    def dataset(path, **collect):
        jd.write_dataset(path, make_episodes(1, length=(5, 5), image_shape=(8, 8), seed=0), GHOST,
                         source="test", extra_meta={"collect": collect} if collect else None)
        return path

    old = dataset(tmp_path / "old", episodes=2500, seed=0, render_size=64)
    out = tmp_path / "out"
    refused_by(capsys, ps.main, ["run", "--dataset", str(old), "--out", str(out)],
               r"old: collected with episodes 2500 \(this run: --demos 5000\), render_size 64 "
               r"\(this run: --image-size 96\); pass another --dataset")
    imported = dataset(tmp_path / "imported")
    refused_by(capsys, ps.main, ["run", "--dataset", str(imported), "--out", str(out)],
               r"no 'extra.collect' key: not a sims.collect dataset")
    assert not out.exists()
    same = dataset(tmp_path / "same", episodes=5000, seed=0, render_size=96)
    ps._check_study_dataset(same, argparse.Namespace(demos=5000, data_seed=0, image_size=96))


def test_a_flag_mistake_is_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        ps.main(["stage", "--encoding", "absx"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid choice: 'absx'" in err and "usage" not in err


def test_the_warm_compiles_are_the_evaluations_commands_without_their_output(tmp_path,
                                                                             monkeypatch):
    """What a stage compiles beside training: one `--compile-only` evaluation per execution
    mode, each the command of that mode's evaluation with --out replaced (so the cached
    program is the one the evaluation runs)."""
    p = argparse.ArgumentParser()
    ps._add_stage_flags(p)
    a = p.parse_args(["--final-exec", "chunk:50", "chunk:10", "--eval-at", "1000",
                      "--probe-exec", "chunk:10", "--episodes", "600", "--eval-batch", "512",
                      "--eval-arg=--steps=40"])
    started = []

    class FakePopen:
        def __init__(self, cmd, **kw):
            started.append(cmd)

    monkeypatch.setattr(ps.subprocess, "Popen", FakePopen)
    train = tmp_path / "train"
    # chunk:50 and chunk:10 at 512 worlds (the finals), chunk:10 at 256 (the probe's)
    assert len(ps._warm_evaluations(a, train, 1000, tmp_path)) == 3
    for (mode, episodes), cmd in zip((("chunk:50", 600), ("chunk:10", 600), ("chunk:10", 256)),
                                     started):
        real = ps._eval_cmd(a, train, 1000, "id", episodes, mode, tmp_path / "final",
                            references=False)
        i = real.index("--out")
        assert cmd == real[:i] + ["--compile-only"] + real[i + 2:]
    assert "--steps=40" in started[0] and all("--expert" not in c for c in started)


def test_the_precompile_is_the_stages_training_on_another_dataset_for_one_step(tmp_path,
                                                                              monkeypatch):
    """`stage --precompile-on D` runs the stage's own jaxact.train command with only the
    dataset and the step count changed (as the trainer resolves them: a repeated flag's last
    value wins), so the programs it puts in the cache are the stage's; it writes nothing of
    the stage."""
    from jaxact.train.__main__ import parse

    other = tmp_path / "few"
    other.mkdir()
    (other / "CURRENT").write_text("v000001\n")
    flags = ["--steps", "5836", "--warmup", "200", "--lr", "6.08e-5", "--lr-end", "2e-5",
             "--train-arg=--s0-noise=0.01", "--out", str(tmp_path / "study")]
    seen = []
    monkeypatch.setattr(ps, "run_until", lambda cmd, logf, seconds: seen.append(cmd) or 0)
    assert ps.main(["stage", "--encoding", "eps", *flags, "--precompile-on", str(other)]) == 0
    assert not (tmp_path / "study").exists()
    p = argparse.ArgumentParser()
    ps._add_stage_flags(p)
    a = p.parse_args(flags)
    a.encoding, a.seed = "eps", 0
    stage_cfg = parse(ps._train_cmd(a, tmp_path / "train")[3:]).to_dict()
    pre_cfg = parse(seen[0][3:]).to_dict()
    assert (pre_cfg["dataset"], pre_cfg["steps"]) == (str(other), 1)
    assert {k: v for k, v in pre_cfg.items() if k not in ("dataset", "steps", "out")} == {
        k: v for k, v in stage_cfg.items() if k not in ("dataset", "steps", "out")}
    assert stage_cfg["decay_steps"] == 5636 and stage_cfg["s0_noise"] == 0.01
    assert ps.main(["stage", "--precompile-on", str(tmp_path / "none")]) == 2
