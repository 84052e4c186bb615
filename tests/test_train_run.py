"""End-to-end `jaxact.train` on a small real dataset (jaxact.datasets), real Orbax, real
jax.sharding: overfitting, 8 devices vs 1, SIGKILL + --resume, corrupt checkpoint fallback,
SIGTERM, non-finite loss, feature cache.

Every in-process run uses one tiny configuration, so they share one compiled train step.
"""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxact.datasets as jd
from jaxact import _xla, checkpoint
from jaxact.config import preset
from jaxact.spec import GHOST
from jaxact.train import EXIT_NONFINITE, Feeder, init_state, make_train_step, run, step_key

# Frozen backbone (the paper's setting): the feature-cache test can then reuse these runs.
# No dropout: its threefry bits cost more CPU compile time than the rest of the model.
TINY = dict(steps=8, batch_size=8, chunk=8, hidden=32, ff=64, heads=4, enc_layers=1,
            dec_layers=2, cvae_layers=1, latent=8, dropout=0.0, lr=1e-3, lr_end=1e-4,
            warmup=2, decay_steps=20, ckpt_every=3, ckpt_keep=3, log_every=1, progress=False,
            val_fraction=0.2, val_every=0, freeze_backbone=True)


def _flags(d):
    out = []
    for k, v in d.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            out.append(flag if v else "--no-" + k.replace("_", "-"))
        else:
            out += [flag, str(v)]
    return out


def _losses(out: Path) -> dict[int, float]:
    """step -> loss from metrics.jsonl (a resumed run's later lines win)."""
    d = {}
    for line in (out / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        d[r["step"]] = r["loss"]
    return d


@pytest.fixture(scope="session")
def base_cfg(train_dataset):
    return preset("quickstart", dataset=str(train_dataset), **TINY)


@pytest.fixture(scope="session")
def uninterrupted(base_cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "a"
    result = run(dataclasses.replace(base_cfg, out=str(out)))
    return out, result


@pytest.fixture(scope="session")
def killed_on_8_devices(base_cfg, tmp_path_factory):
    """A run on 8 (virtual CPU) devices in a subprocess, SIGKILLed after its first checkpoint."""
    out = tmp_path_factory.mktemp("run") / "killed"
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count=8 {_xla.cpu_flags()}".strip()
    cfg = {**TINY, "dataset": base_cfg.dataset, "out": str(out)}
    proc = subprocess.Popen([sys.executable, "-m", "jaxact.train", *_flags(cfg)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 400
    first = out / "checkpoints" / "3"
    while not first.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    output = proc.communicate()[0].decode(errors="replace")
    assert first.exists(), f"the 8-device run wrote no checkpoint:\n{output[-3000:]}"
    return out, proc.returncode, output


def test_run_writes_checkpoints_metadata_and_logs(uninterrupted, base_cfg):
    out, result = uninterrupted
    assert (result.status, result.start_step, result.end_step) == ("done", 0, 8)
    assert sorted(int(p.name) for p in (out / "checkpoints").iterdir()) == [3, 6, 8]
    assert sorted(_losses(out)) == list(range(1, 9))  # logged at the completed-step count
    rec = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert {"loss", "l1", "kl", "lr", "grad_norm", "samples_per_s"} <= set(rec)
    assert list((out / "tb").glob("events.out.tfevents.*"))
    params, meta = checkpoint.load(out)
    assert meta["step"] == 8 and meta["config"] == base_cfg.to_dict() | {"out": str(out)}
    assert meta["data"]["encoding"] == "eps" and meta["data"]["chunk"] == 8
    assert set(json.loads(meta["data"]["stats"])) == {"state", "ft", "action"}
    assert meta["data"]["spec"]["joint_names"] == list(GHOST.joint_names)
    assert meta["act_config"]["n_cameras"] == 3 and meta["image_shape"] == [32, 32]
    assert all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(params))
    # Frozen backbone: 8 steps of AdamW (weight decay included) left it exactly at its init;
    # everything else moved.
    init = init_state(base_cfg, base_cfg.act_config(3), (32, 32))["params"]
    for a, b in zip(jax.tree_util.tree_leaves(params["backbone"]),
                    jax.tree_util.tree_leaves(init["backbone"])):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(params["feature_proj"]["kernel"], init["feature_proj"]["kernel"])


def test_overfits_one_batch(base_cfg):
    cfg = base_cfg
    ds = jd.open_dataset(cfg.dataset)
    pipe = jd.BatchPipeline(ds, encoding=cfg.encoding, chunk=cfg.chunk, batch_size=cfg.batch_size)
    act_cfg = cfg.act_config(3)
    step_fn, _ = make_train_step(*step_key(cfg, act_cfg))
    feed = Feeder(jax.sharding.Mesh(np.asarray(jax.devices()), ("data",)), cfg.batch_size)
    state = jax.device_put(init_state(cfg, act_cfg, (32, 32)), feed.replicated)
    b = pipe.batch(0)
    batch = feed({k: b[k] for k in ("images", "state", "ft", "actions", "action_mask")})
    rng = jax.device_put(jax.random.PRNGKey(0), feed.replicated)
    losses = []
    for _ in range(150):
        state, m = step_fn(state, batch, rng, np.float32(1e-3))
        losses.append(float(m["loss"]))
    assert np.mean(losses[-5:]) < np.mean(losses[:3]) / 10, losses[::10]


def test_eight_devices_match_one(killed_on_8_devices, uninterrupted):
    out8, rc, output = killed_on_8_devices
    one = _losses(uninterrupted[0])
    eight = _losses(out8)
    assert len(eight) >= 3, output[-2000:]
    for step, loss in eight.items():
        np.testing.assert_allclose(loss, one[step], rtol=1e-4, err_msg=f"step {step}")


def test_sigkill_then_resume_reproduces_the_losses(killed_on_8_devices, uninterrupted, base_cfg):
    out8, rc, output = killed_on_8_devices
    assert rc == -signal.SIGKILL, f"the run was not killed mid-way (rc {rc}):\n{output[-2000:]}"
    run_dir = out8.parent / "resumed"
    shutil.copytree(out8, run_dir)
    complete = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    result = run(dataclasses.replace(base_cfg, out=str(run_dir), resume=True))
    assert result.status == "done" and result.start_step == max(complete) and result.end_step == 8
    resumed, one = _losses(run_dir), _losses(uninterrupted[0])
    for step in range(result.start_step + 1, 9):
        # The first steps ran on 8 devices (reduction order differs at ~1e-7): allclose.
        np.testing.assert_allclose(resumed[step], one[step], rtol=1e-4, err_msg=f"step {step}")


def test_corrupt_latest_checkpoint_falls_back_to_the_previous(uninterrupted, base_cfg, tmp_path):
    src, _ = uninterrupted
    run_dir = tmp_path / "corrupt"
    shutil.copytree(src, run_dir)
    files = sorted((run_dir / "checkpoints" / "8" / "state").rglob("*"),
                   key=lambda p: p.stat().st_size if p.is_file() else -1)
    victim = files[-1]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])  # truncated, as by a full disk
    messages = []
    t0 = time.perf_counter()
    result = run(dataclasses.replace(base_cfg, out=str(run_dir), resume=True),
                 log=messages.append)
    wall = time.perf_counter() - t0
    assert any("corrupt" in m and "/8" in m for m in messages), messages
    # The set-up before the first step is reported phase by phase, restore included, and the
    # phases add up to the stated total, which the run's own wall time bounds.
    (setup,) = [m for m in messages if m.startswith("jaxact.train: set up in ")]
    total = float(setup.split("set up in ")[1].split(" s")[0])
    parts = dict(p.rsplit(" ", 2)[:2] for p in setup.split("(", 1)[1].rstrip(")").split(", "))
    assert {"data", "init", "restore"} <= parts.keys(), setup
    assert abs(sum(map(float, parts.values())) - total) <= 0.05 * len(parts), setup
    assert 0 < total < wall
    assert result.start_step == 6 and result.end_step == 8
    assert list((run_dir / "corrupt_checkpoints").iterdir())
    resumed, one = _losses(run_dir), _losses(src)
    for step in (7, 8):
        assert resumed[step] == one[step]  # same device count: bit-exact continuation
    p_resumed, _ = checkpoint.load(run_dir, step=8)
    p_one, _ = checkpoint.load(src, step=8)
    for a, b in zip(jax.tree_util.tree_leaves(p_resumed), jax.tree_util.tree_leaves(p_one)):
        np.testing.assert_array_equal(a, b)


def test_sigterm_saves_then_resume_is_exact(uninterrupted, base_cfg, tmp_path):
    run_dir = tmp_path / "term"
    metrics = run_dir / "metrics.jsonl"

    def terminate_after_two_steps():
        deadline = time.time() + 300
        while time.time() < deadline:
            if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.002)

    threading.Thread(target=terminate_after_two_steps, daemon=True).start()
    cfg = dataclasses.replace(base_cfg, out=str(run_dir), steps=200, ckpt_every=1000)
    result = run(cfg)
    assert result.status == "sigterm" and result.exit_code == 143
    assert result.last_checkpoint == result.end_step
    assert (run_dir / "checkpoints" / str(result.end_step)).exists()
    if result.end_step < 8:
        run(dataclasses.replace(cfg, steps=8, resume=True))
    got, one = _losses(run_dir), _losses(uninterrupted[0])
    for step in range(1, 9):
        assert got[step] == one[step], step


def _step_that_fails_on_call(n, sigterm, monkeypatch):
    """The train step, failing on its n-th call as XLA's GPU compiler does when a SIGTERM to
    the process group has stopped its ptxas subprocesses (seen on an H200, 2026-12-25)."""
    import jaxact.train as train_module

    real = train_module.make_train_step
    calls = []

    def make(*key):
        step_fn, rest = real(*key)

        def step(*args):
            calls.append(1)
            if len(calls) == n:
                if sigterm:
                    os.kill(os.getpid(), signal.SIGTERM)
                raise jax.errors.JaxRuntimeError("INTERNAL: No candidates could be compiled.")
            return step_fn(*args)
        return step, rest
    monkeypatch.setattr(train_module, "make_train_step", make)


def test_a_step_failing_after_sigterm_is_a_stop_that_resume_continues(
        uninterrupted, base_cfg, tmp_path, monkeypatch):
    run_dir = tmp_path / "term_in_step"
    cfg = dataclasses.replace(base_cfg, out=str(run_dir), steps=8, ckpt_every=3)
    _step_that_fails_on_call(5, True, monkeypatch)
    messages = []
    result = run(cfg, log=messages.append)
    assert result.status == "sigterm" and result.exit_code == 143
    assert result.last_checkpoint == result.end_step == 3  # step 5 failed; step 3 was saved
    text = "\n".join(messages)
    assert "SIGTERM, and then the step failed" in text and "No candidates" in text, text
    monkeypatch.undo()
    resumed = run(dataclasses.replace(cfg, resume=True))
    assert (resumed.start_step, resumed.end_step, resumed.status) == (3, 8, "done")
    got, one = _losses(run_dir), _losses(uninterrupted[0])
    for step in range(1, 9):
        assert got[step] == one[step], step


def test_a_step_failing_without_sigterm_raises(base_cfg, tmp_path, monkeypatch):
    _step_that_fails_on_call(1, False, monkeypatch)
    with pytest.raises(jax.errors.JaxRuntimeError, match="No candidates"):
        run(dataclasses.replace(base_cfg, out=str(tmp_path / "fails")))


def test_nonfinite_loss_stops_and_keeps_the_last_good_checkpoint(base_cfg, tmp_path):
    # lr 1e30 after a zero-lr first step: the second update blows the weights up to ~1e30 and
    # the next forward pass overflows.
    cfg = dataclasses.replace(base_cfg, out=str(tmp_path / "nan"), lr=1e30, lr_end=1e29,
                              warmup=1, ckpt_every=1)
    messages = []
    result = run(cfg, log=messages.append)
    assert result.status == "nonfinite" and result.exit_code == EXIT_NONFINITE
    assert result.end_step < cfg.steps
    text = "\n".join(messages)
    assert "non-finite loss at step" in text and "last good checkpoint" in text
    steps = sorted(int(p.name) for p in (tmp_path / "nan" / "checkpoints").iterdir())
    assert steps and steps[-1] == result.last_checkpoint <= result.end_step
    params, meta = checkpoint.load(tmp_path / "nan")
    assert all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(params))


def test_refuses_to_overwrite_and_checks_resume_config(uninterrupted, base_cfg, tmp_path):
    src, _ = uninterrupted
    with pytest.raises(ValueError, match="already holds checkpoints"):
        run(dataclasses.replace(base_cfg, out=str(src)))
    run_dir = tmp_path / "cfg"
    shutil.copytree(src, run_dir)
    with pytest.raises(ValueError, match="hidden: saved 32, given 64"):
        run(dataclasses.replace(base_cfg, out=str(run_dir), resume=True, hidden=64))


def test_missing_dataset_explains_itself(base_cfg, tmp_path, capsys):
    with pytest.raises(ValueError, match="no such directory"):
        run(dataclasses.replace(base_cfg, preset="sim", dataset=str(tmp_path / "none"),
                                out=str(tmp_path / "o1")))
    # The library never generates data, quickstart preset or not.
    cfg = dataclasses.replace(base_cfg, dataset=str(tmp_path / "none"), out=str(tmp_path / "o2"))
    with pytest.raises(ValueError, match="no such directory"):
        run(cfg)
    # The CLI generates only the default quickstart path: a mistyped path is a one-line error
    # (exit 2) and starts no simulation.
    from jaxact.train.__main__ import main

    code = main(["--dataset", str(tmp_path / "typo"), "--out", str(tmp_path / "o3")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "typo: no such directory" in err[0], err
    assert not (tmp_path / "typo").exists()
    # Refused runs leave no run directory behind; --resume of a run that does not exist is an
    # error, not a fresh start.
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o3").exists()
    with pytest.raises(ValueError, match="holds no checkpoints to continue"):
        run(dataclasses.replace(base_cfg, resume=True, out=str(tmp_path / "no_such_run")))
    assert not (tmp_path / "no_such_run").exists()


def test_phase_times_add_up_each_phase_and_survive_errors():
    from jaxact.train import PhaseTimes

    ticks = iter([-5.0, 0.0, 2.0, 10.0, 40.4, 50.0, 51.0, 60.0, 60.5])  # the first: its creation
    times = PhaseTimes(clock=lambda: next(ticks))
    with times.phase("dataset"):
        pass
    with times.phase("training"):
        pass
    with pytest.raises(RuntimeError):  # a phase that fails still counts its time
        with times.phase("evaluation"):
            raise RuntimeError("boom")
    with times.phase("training"):  # a phase run twice adds up
        pass
    assert times.seconds == pytest.approx({"dataset": 2.0, "training": 30.9, "evaluation": 1.0})
    assert times.summary() == "34 s (dataset 2 s, training 31 s, evaluation 1 s)"
    # laps: each ends the phase begun at the previous lap (or at creation); digits as asked
    ticks = iter([100.0, 100.25, 103.0])
    laps = PhaseTimes(clock=lambda: next(ticks))
    laps.lap("data")
    laps.lap("init")
    assert laps.summary(digits=2) == "3.00 s (data 0.25 s, init 2.75 s)"


def test_feature_cache_trains_exactly_like_recomputing(uninterrupted, base_cfg, tmp_path):
    # Frozen backbone, no augmentation: cached features must give the same losses as the
    # backbone recomputed every step (the uninterrupted run).
    messages = []
    run(dataclasses.replace(base_cfg, out=str(tmp_path / "cached"), steps=3, ckpt_every=100,
                            cache_backbone_features=True), log=messages.append)
    assert any("feature cache: computing" in m for m in messages), messages
    # ... and its batches carried no camera frames (the pipeline it trained from says so)
    assert any("batches carry no images" in m for m in messages), messages
    assert list((tmp_path / "cached" / "feature_cache").glob("*.npy"))
    a, b = _losses(uninterrupted[0]), _losses(tmp_path / "cached")
    for step in range(1, 4):
        np.testing.assert_allclose(b[step], a[step], rtol=1e-5, err_msg=f"step {step}")


# ================================================== resume / --init-from on a grown dataset

def test_split_is_stable_under_appends(train_dataset, tmp_path):
    """split_episodes(previous=...): the old episodes keep their side, appended ones train."""
    from jaxact.datasets.synthetic import make_episodes

    data = tmp_path / "d"
    shutil.copytree(train_dataset, data)
    tr, va = jd.split_episodes(jd.open_dataset(data), 0.3, seed=4)
    jd.append_episodes(data, make_episodes(3, length=(20, 30), image_shape=(32, 32), seed=9))
    ds = jd.open_dataset(data)
    tr2, va2 = jd.split_episodes(ds, previous={"num_episodes": 8, "train": tr.tolist()})
    assert va2.tolist() == va.tolist() and tr2.tolist() == tr.tolist() + [8, 9, 10]
    with pytest.raises(ValueError, match="covered 12 episodes but .* has 11"):
        jd.split_episodes(ds, previous={"num_episodes": 12, "train": tr.tolist()})
    # base=8: a fresh split of the first 8 (the same permutation), the 3 after them train
    tr3, va3 = jd.split_episodes(ds, 0.3, seed=4, base=8)
    assert (tr3.tolist(), va3.tolist()) == (tr2.tolist(), va2.tolist())
    assert jd.split_episodes(ds, 0.3, seed=4, base=11)[1].tolist() == jd.split_episodes(
        ds, 0.3, seed=4)[1].tolist()
    for bad in (0, 12):
        with pytest.raises(ValueError, match=f"base {bad} episodes, but .* has 11"):
            jd.split_episodes(ds, 0.3, seed=4, base=bad)


@pytest.fixture(scope="module")
def grown(base_cfg, tmp_path_factory):
    """A 3-step run on a copy of the training dataset; then 2 episodes appended to the copy."""
    from jaxact.datasets.synthetic import make_episodes

    base = tmp_path_factory.mktemp("grown")
    data = base / "data"
    shutil.copytree(base_cfg.dataset, data)
    cfg = dataclasses.replace(base_cfg, dataset=str(data), out=str(base / "run"), steps=3)
    assert run(cfg, log=lambda *a: None).status == "done"
    _, meta3 = checkpoint.load(base / "run", step=3)
    jd.append_episodes(data, make_episodes(2, length=(20, 30), image_shape=(32, 32), seed=7))
    return cfg, meta3


def _eps_state_mean(ds, episodes) -> np.ndarray:
    """Mean of the eps-encoded state over every frame of `episodes` (rails minus s0)."""
    enc = []
    for i in episodes:
        s = np.asarray(ds.episode(i)["state"], np.float64)
        e = s.copy()
        e[:, list(GHOST.rail_dims)] -= s[0, list(GHOST.rail_dims)]
        enc.append(e)
    return np.concatenate(enc).mean(0)


def test_resume_after_an_append_trains_the_new_episodes_with_new_statistics(grown, tmp_path):
    cfg, meta3 = grown
    run_dir = tmp_path / "run"
    shutil.copytree(cfg.out, run_dir)
    messages = []
    result = run(dataclasses.replace(cfg, out=str(run_dir), steps=5, resume=True),
                 log=messages.append)
    assert (result.status, result.start_step, result.end_step) == ("done", 3, 5)
    text = "\n".join(messages)
    assert "grew from 8 to 10 episodes (version 1 -> 2)" in text, text
    assert "statistics recomputed" in text
    assert len(_losses(run_dir)) == 5  # 3 steps logged before, 2 after the resume
    _, meta5 = checkpoint.load(run_dir, step=5)
    old, new = meta3["data"]["dataset"], meta5["data"]["dataset"]
    # The old episodes keep their side; the appended ones (8, 9) are trained on.
    assert new["episodes"] == sorted(old["episodes"] + [8, 9])
    assert new["split"]["val_episodes"] == old["split"]["val_episodes"] == sorted(
        set(range(8)) - set(old["episodes"]))
    assert (new["version"], new["total_episodes"], old["total_episodes"]) == (2, 10, 8)
    assert new["split"]["rule"].startswith("stable-under-appends")
    # The recorded statistics are those of the grown training split (checked against numpy),
    # and differ from the checkpoint's.
    ds = jd.open_dataset(cfg.dataset)
    got = np.asarray(json.loads(meta5["data"]["stats"])["state"]["mean"])
    np.testing.assert_allclose(got, _eps_state_mean(ds, new["episodes"]), rtol=1e-5, atol=1e-6)
    was = np.asarray(json.loads(meta3["data"]["stats"])["state"]["mean"])
    np.testing.assert_allclose(was, _eps_state_mean(ds, old["episodes"]), rtol=1e-5, atol=1e-6)
    assert not np.allclose(got, was)


def test_resume_refuses_another_or_a_rewritten_dataset_and_accepts_a_moved_copy(grown, tmp_path):
    from jaxact.datasets.synthetic import make_episodes

    cfg, _ = grown
    run_dir = tmp_path / "run"
    shutil.copytree(cfg.out, run_dir)
    resume = dataclasses.replace(cfg, out=str(run_dir), steps=4, resume=True)
    other = tmp_path / "other"
    jd.write_dataset(other, make_episodes(8, length=(20, 30), image_shape=(32, 32), seed=3), GHOST)
    with pytest.raises(ValueError, match="is not the dataset the checkpoint was trained on"):
        run(dataclasses.replace(resume, dataset=str(other)))
    moved = tmp_path / "moved"
    shutil.copytree(cfg.dataset, moved)
    jd.write_dataset(moved, make_episodes(10, length=(20, 30), image_shape=(32, 32), seed=4),
                     GHOST, overwrite=True)  # rewritten in place: other parts
    with pytest.raises(ValueError, match="differs from the checkpoint's part p000001"):
        run(dataclasses.replace(resume, dataset=str(moved)))
    shutil.rmtree(moved)
    shutil.copytree(cfg.dataset, moved)  # the same data elsewhere: allowed, and said
    messages = []
    result = run(dataclasses.replace(resume, dataset=str(moved)), log=messages.append)
    assert result.start_step == 3 and result.end_step == 4
    assert any("the checkpoint recorded it at" in m and "same parts" in m for m in messages)


def _adam_counts(state) -> list[int]:
    return [int(np.asarray(leaf)) for path, leaf in
            jax.tree_util.tree_flatten_with_path(state["opt_state"])[0]
            if "count" in jax.tree_util.keystr(path)]


def test_init_from_takes_the_weights_only_and_keeps_the_split(grown, tmp_path):
    cfg, meta3 = grown
    messages = []
    # warm-up 2: lr(0) = 0, so after one step the weights are exactly the loaded ones.
    out = tmp_path / "init"
    result = run(dataclasses.replace(cfg, out=str(out), steps=1, warmup=2, init_from=cfg.out),
                 log=messages.append)
    assert (result.start_step, result.end_step) == (0, 1)
    assert any(m.startswith("--init-from: weights of") for m in messages), messages
    ck = checkpoint.Checkpointer(out)
    _, state, meta1 = ck.restore_latest()
    ck.close()
    ck = checkpoint.Checkpointer(cfg.out)
    _, src, _ = ck.restore_latest()
    ck.close()
    for a, b in zip(jax.tree_util.tree_leaves(state["params"]),
                    jax.tree_util.tree_leaves(src["params"])):
        np.testing.assert_array_equal(a, b)
    # A fresh optimizer: Adam's step count restarted (1 step here, 3 in the source run).
    assert set(_adam_counts(state)) == {1} and set(_adam_counts(src)) == {3}
    assert meta1["init_from"]["step"] == 3 and meta1["init_from"]["path"].endswith("checkpoints/3")
    # The split of the source run, with the appended episodes on the training side.
    assert meta1["data"]["dataset"]["episodes"] == sorted(
        meta3["data"]["dataset"]["episodes"] + [8, 9])
    # Another model configuration is refused clearly and leaves nothing behind.
    with pytest.raises(ValueError, match="its model does not match this configuration"):
        run(dataclasses.replace(cfg, out=str(tmp_path / "wide"), hidden=64, init_from=cfg.out))
    assert not (tmp_path / "wide").exists()


def test_init_from_a_recollected_copy_splits_its_first_episodes_afresh(grown, tmp_path):
    """The same recipe collected elsewhere (other bytes) and then grown by 2 episodes: the
    checkpoint's split cannot apply, and --split-base 8 splits the first 8 afresh (here the
    checkpoint's validation ids: the same seed, fraction and count) while both new ones train;
    without it the fresh split covers all 10, and a new one may land in validation."""
    from jaxact.datasets.synthetic import make_episodes

    cfg, meta3 = grown
    data = tmp_path / "recollected"
    jd.write_dataset(data, make_episodes(8, length=(20, 30), image_shape=(32, 32), seed=11),
                     GHOST)
    jd.append_episodes(data, make_episodes(2, length=(20, 30), image_shape=(32, 32), seed=7))
    messages = []
    out = tmp_path / "init"
    result = run(dataclasses.replace(cfg, dataset=str(data), out=str(out), steps=1,
                                     init_from=cfg.out, split_base=8), log=messages.append)
    assert result.status == "done"
    text = "\n".join(messages)
    assert "its split does not apply" in text and "over its first 8 episodes" in text, text
    assert "the checkpoint's validation episodes by id" in text, text
    _, meta1 = checkpoint.load(out)
    d, old = meta1["data"]["dataset"], meta3["data"]["dataset"]
    assert d["episodes"] == sorted(old["episodes"] + [8, 9])
    assert d["split"]["val_episodes"] == old["split"]["val_episodes"]
    assert d["split"]["base_episodes"] == 8
    # another training seed splits with the checkpoint's split seed: the same validation ids
    seeded = tmp_path / "init_seed"
    run(dataclasses.replace(cfg, dataset=str(data), out=str(seeded), steps=1, init_from=cfg.out,
                            split_base=8, seed=cfg.seed + 5), log=lambda *a, **k: None)
    d5 = checkpoint.load(seeded)[1]["data"]["dataset"]
    assert d5["split"]["val_episodes"] == old["split"]["val_episodes"]
    assert d5["split"]["seed"] == old["split"]["seed"] != cfg.seed + 5
    _, val5 = jd.split_episodes(jd.open_dataset(data), cfg.val_fraction, seed=cfg.seed + 5, base=8)
    assert sorted(val5.tolist()) != sorted(old["split"]["val_episodes"])  # (--seed's would differ)
    with pytest.raises(ValueError, match=r"--split-base 11: .* has only 10 episodes"):
        run(dataclasses.replace(cfg, dataset=str(data), out=str(tmp_path / "x"), steps=1,
                                split_base=11))
    assert not (tmp_path / "x").exists()


def test_init_from_a_bfloat16_weights_file(grown, tmp_path):
    """`python -m jaxact.checkpoint weights` -> one .npz that --init-from starts from: the new
    run's weights are the source's rounded to bfloat16 (rounding checked by integer arithmetic on
    the float32 bits, not by the cast the writer uses), and a float32 file gives them exactly."""
    from jaxact.checkpoint import load_weights, main as checkpoint_main

    cfg, meta3 = grown
    bf16, f32 = tmp_path / "w_bf16.npz", tmp_path / "w_f32.npz"
    assert checkpoint_main(["weights", cfg.out, "--out", str(bf16)]) == 0
    assert checkpoint_main(["weights", cfg.out, "--out", str(f32), "--dtype", "float32"]) == 0
    ck = checkpoint.Checkpointer(cfg.out)
    _, src, _ = ck.restore_latest()
    ck.close()

    def nearest_bfloat16(x):  # round half to even on the top 16 bits
        bits = np.asarray(x, np.float32).view(np.uint32).astype(np.uint64)
        rounded = (bits + 0x7FFF + ((bits >> 16) & 1)) >> 16 << 16
        return rounded.astype(np.uint32).view(np.float32)

    params, meta = load_weights(bf16)
    assert meta["weights_file"]["step"] == 3 and meta["weights_file"]["dtype"] == "bfloat16"
    assert meta["state_checksum"] == meta3["state_checksum"]
    assert bf16.stat().st_size < 0.6 * f32.stat().st_size
    for path, leaf in jax.tree_util.tree_flatten_with_path(src["params"])[0]:
        got = params
        for e in path:
            got = got[e.key]
        np.testing.assert_array_equal(got, nearest_bfloat16(leaf))

    for file, expect in ((bf16, nearest_bfloat16), (f32, lambda x: np.asarray(x, np.float32))):
        out = tmp_path / f"from_{file.stem}"
        messages = []
        # warm-up 2: lr(0) = 0, so after one step the weights are exactly the loaded ones.
        run(dataclasses.replace(cfg, out=str(out), steps=1, warmup=2, init_from=str(file)),
            log=messages.append)
        assert any(m.startswith(f"--init-from: weights of {file}") for m in messages), messages
        ck = checkpoint.Checkpointer(out)
        _, state, meta1 = ck.restore_latest()
        ck.close()
        for a, b in zip(jax.tree_util.tree_leaves(state["params"]),
                        jax.tree_util.tree_leaves(src["params"])):
            np.testing.assert_array_equal(a, expect(b))
        assert meta1["init_from"] == {"path": str(file), "step": 3,
                                      "state_checksum": meta3["state_checksum"]}
        # The file carries the source's split: the appended episodes train.
        assert meta1["data"]["dataset"]["episodes"] == sorted(
            meta3["data"]["dataset"]["episodes"] + [8, 9])


def test_weights_file_bad_input(grown, tmp_path, capsys):
    from jaxact.checkpoint import load_weights, main as checkpoint_main

    cfg, _ = grown
    assert checkpoint_main(["weights", str(tmp_path / "none"), "--out", str(tmp_path / "w.npz")]) == 2
    assert "not a jaxact run" in capsys.readouterr().err and not (tmp_path / "w.npz").exists()
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ValueError, match=r"other.npz: not a jaxact weights file"):
        load_weights(other)
    text = tmp_path / "notes.npz"  # not a zip: numpy alone would call it pickled data
    text.write_text("step 20000 weights")
    with pytest.raises(ValueError, match=r"notes.npz: not a jaxact weights file \(not an npz "
                                         r"archive: it begins b'step'"):
        load_weights(text)
    with pytest.raises(ValueError, match=r"gone.npz: no such file"):
        load_weights(tmp_path / "gone.npz")
    with pytest.raises(ValueError, match=r"--init-from .*other.npz: not a jaxact weights file"):
        run(dataclasses.replace(cfg, out=str(tmp_path / "x"), steps=1, init_from=str(other)))
    assert not (tmp_path / "x").exists()


def test_render_size_draws_a_state_dataset_at_another_size(train_dataset, tmp_path):
    """--render-size: a dataset that keeps simulator state is drawn at N x N (the frames the
    cameras would have seen at that size, not a resampling of the recorded size), and the
    pipeline's metadata, which the checkpoint and the rollouts' cameras take, says N."""
    import sims
    from sims import collect, layouts

    from jaxact.train import open_data

    # Two short episodes of real scenes without an expert rollout to compile: the env's own
    # reset pose of each layout, then the carriage sliding 5 cm along X.
    env = sims.make("bottle_recovery", image_size=None)
    rng = np.random.default_rng(5)
    lays = [layouts.sample(jax.random.key(i), "id", e) for i, e in enumerate(("A", "B"))]
    batched = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *lays)
    starts = jax.device_get(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(9), 2),
                                                         batched).data.qpos)
    T = 12
    kept = []
    for lay, start in zip(jax.device_get(lays), starts):
        qpos = np.tile(start, (T, 1))
        qpos[:, env.facts.rail_qpos[0]] += np.linspace(0, 0.05, T, dtype=np.float32)
        joints = qpos[:, env.qpos_ids]
        kept.append({"state": joints, "action": np.roll(joints, -1, 0),
                     "ft": rng.standard_normal((T, 6)).astype(np.float32),
                     "sim": {"qpos": qpos},
                     "sim_episode": {"layout_" + f: np.asarray(getattr(lay, f))
                                     for f in collect.LAYOUT_FIELDS}})
    path = tmp_path / "state16"
    jd.write_dataset(path, kept, GHOST, source=collect.SOURCE, render_shape=(16, 16),
                     extra_meta={"renderer": collect.RENDERER_NAME})
    cfg = dict(dataset=str(path), out=str(tmp_path / "unused"), batch_size=4, chunk=8,
               val_fraction=0.0, progress=False)
    quiet = lambda *a, **k: None  # noqa: E731
    ds, pipe16, _, _ = open_data(preset("quickstart", **cfg), None, quiet)
    _, pipe24, _, _ = open_data(preset("quickstart", render_size=24, **cfg), None, quiet)
    assert pipe16.image_shape == (16, 16) and pipe16.meta()["image_shape"] == [16, 16]
    assert pipe24.image_shape == (24, 24) and pipe24.meta()["image_shape"] == [24, 24]
    b = jax.device_get(pipe24.batch(0))
    ep = ds.episode(int(b["episode_index"][0]))
    t = int(b["frame_index"][0])
    sim = {"qpos": ep["sim"]["qpos"][t:t + 1],
           **{k: v[None] for k, v in ep["sim_episode"].items() if k.startswith("layout_")}}
    want = np.asarray(collect.render_fn(24, GHOST.cameras)(sim))[0].astype(int)
    assert want.std() > 10  # a drawn scene, not an empty frame
    # One frame alone against one of a batch of 4 on device: XLA may round a shading term
    # differently (seen: a few channels off by 1), never more.
    diff = np.abs(b["images"][0].astype(int) - want)
    assert diff.max() <= 1 and np.mean(diff > 0) < 0.01, (diff.max(), np.mean(diff > 0))
    # A dataset of stored images has no state to draw: refused by name, before anything runs.
    with pytest.raises(ValueError, match=r"ds: --render-size 24 is for datasets that keep"):
        open_data(preset("quickstart", **{**cfg, "dataset": str(train_dataset)},
                         render_size=24), None, quiet)
