"""The paper study (issue 17): every encoding trained on the same simulated data, evaluated on
the same layouts, Tables I/II with intervals, from self-contained stages.

    python benchmarks/paper_study.py stage --encoding eps --seed 0 --dataset data/study \
        --out runs/paper_study --steps 20000 --eval-at 5000 10000 15000     # one GPU job
    python benchmarks/paper_study.py run --encodings abs,eps,chunk,statefree --seeds 3 \
        --episodes 2000 --out runs/paper_study                               # the whole study
    python benchmarks/paper_study.py report --out runs/paper_study

A stage trains one (encoding, seed) with `python -m jaxact.train` and, while it trains,
evaluates the checkpoints named by `--eval-at` with `python -m jaxact.evaluate` (ID layouts,
`--probe-episodes`), so one job measures success at several step counts (the pilot's question:
how many steps does the task need). The last checkpoint — fixed in advance, never picked — is
evaluated on `--episodes` independent layouts per split (ID and OOD, environment B, seed 0:
the same layouts for every encoding and seed) in every `--final-exec` mode, and with
`--fit-probe N` on N of its own training demonstrations (fit or generalization?). The stage writes
`<out>/<encoding>_s<seed>/stage.json` (JSON: the figures, the checkpoint's hash, the
timings) and `policy_bf16.npz` (the last checkpoint exported with bfloat16 weights: the
numpy-only policy at half the float32 size) and is skipped when stage.json exists, so `run`
resumes where it stopped. Everything
runs in subprocesses with the JAX persistent compilation cache on, so the evaluator's
compilation (CPU-bound on a GPU host) overlaps training, and later evaluations are cache hits.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from jaxact._cli import OneLineParser  # noqa: E402  (jax-free)
from jaxact._files import atomic_write_text  # noqa: E402  (jax-free)
from jaxact.plots import pyplot, save_figure  # noqa: E402  (jax-free)
STAGE_SCHEMA = 1
# jaxact.evaluate's row names of the references -> the keys a stage stores them under.
REFERENCE_ROWS = {"scripted expert": "expert", "hold start pose (floor)": "hold",
                  "nearest demo, open loop (eps frame)": "replay"}
ENCODINGS = ("abs", "eps", "chunk", "statefree")


# An evaluation is stopped this long before --deadline-s: the time left to write stage.json
# (the bf16 export is skipped on its own within final_reserve_s / 2 of the deadline).
DEADLINE_MARGIN_S = 15.0


# The accelerator a `run --devices` worker thread's stage runs on (its subprocesses inherit it
# as CUDA_VISIBLE_DEVICES); unset: the process's own.
_WORKER = threading.local()


def _log(msg: str) -> None:
    tag = getattr(_WORKER, "tag", "")  # which stage speaks, when several run at once
    print(f"[paper_study {time.strftime('%H:%M:%S')}{tag}] {msg}", flush=True)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    device = getattr(_WORKER, "device", None)
    if device is not None:
        env["CUDA_VISIBLE_DEVICES"] = device
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    # Trainer and evaluator share one accelerator: allocate on demand, not 75% each.
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def _atomic_json(path: Path, doc) -> None:
    atomic_write_text(path, json.dumps(doc, indent=1, sort_keys=True))


def _done_steps(train_dir: Path) -> set[int]:
    """Checkpoint steps Orbax has committed (it writes a temporary directory, then renames it
    to the bare step number)."""
    ck = train_dir / "checkpoints"
    if not ck.is_dir():
        return set()
    return {int(p.name) for p in ck.iterdir() if p.is_dir() and p.name.isdigit()}


def _train_cmd(a, train_dir: Path) -> list[str]:
    cmd = [sys.executable, "-m", "jaxact.train", "--preset", a.preset, "--encoding", a.encoding,
           "--seed", str(a.seed), "--dataset", a.dataset, "--out", str(train_dir),
           "--steps", str(a.steps), "--ckpt-every", str(a.ckpt_every), "--ckpt-keep", "1000",
           "--log-every", str(a.log_every), "--no-progress"]
    if a.image_size:
        cmd += ["--image-size", str(a.image_size)]
    if a.precision:
        cmd += ["--precision", a.precision]
    if a.decay_to_end:  # the cosine decay spans this job's steps (after the warm-up)
        warm = a.warmup if a.warmup is not None else min(1000, a.steps // 10)
        cmd += ["--warmup", str(warm), "--decay-steps", str(max(1, a.steps - warm))]
    if a.batch_size:
        cmd += ["--batch-size", str(a.batch_size)]
    if a.lr:
        cmd += [f"--lr={a.lr:g}"]
    if a.lr_end:
        cmd += [f"--lr-end={a.lr_end:g}"]
    cmd += a.train_arg  # last: a --train-arg overrides any flag above
    if _done_steps(train_dir):
        cmd.append("--resume")  # a stage cut short goes on from its last checkpoint
    return cmd


def run_until(cmd: list[str], logf, seconds: float | None) -> int | None:
    """Run `cmd` (output to `logf`) for at most `seconds`: its exit code, or None when it was
    stopped at the limit (SIGTERM, then SIGKILL 10 s later) -- so a stage under a deadline
    still writes its results instead of being killed with them by the job's own timeout."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=logf, stderr=subprocess.STDOUT)
    try:
        return proc.wait(timeout=None if seconds is None else max(seconds, 1.0))
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return None


def _time_left(deadline: float | None) -> float | None:
    """Seconds an evaluation may run: up to the deadline, less a margin to write the stage's
    JSON (None: no deadline)."""
    return None if deadline is None else deadline - DEADLINE_MARGIN_S - time.time()


def _eval_cmd(a, train_dir: Path, step: int, split: str, episodes: int, exec_mode: str,
              out: Path | None, references: bool) -> list[str]:
    """The jaxact.evaluate command of one evaluation (out None: --compile-only, its program)."""
    cmd = [sys.executable, "-m", "jaxact.evaluate", "--checkpoint", str(train_dir),
           "--step", str(step), "--split", split, "--episodes", str(episodes),
           "--batch", str(a.eval_batch), "--exec", exec_mode, "--no-progress"]
    cmd += ["--compile-only"] if out is None else ["--out", str(out)]
    if split != "train":  # --split train: the checkpoint's own demonstrations are the layouts
        cmd += ["--seed", str(a.eval_seed), "--environment", "B"]
    # The references beside the first final evaluation: the expert (the ceiling), the floor
    # (hold the start pose) and the nearest demonstration replayed open-loop (needs cameras?).
    cmd += ["--expert", "--hold", "--replay"] if references else ["--no-expert"]
    return cmd + a.eval_arg


def _warm_evaluations(a, train_dir: Path, step: int, sdir: Path) -> list[subprocess.Popen]:
    """Compile the policy rollouts of the stage's evaluations (`jaxact.evaluate --compile-only`
    on checkpoint `step`: the program depends on the architecture, the execution mode and the
    world count, not on the weights) in the background while training goes on, so each
    evaluation loads its program from the compilation cache instead of compiling it after
    training (~2-3 min on a GPU host). One process per (execution mode, world count); the fit
    probe shares the first final mode's program when it has as many worlds."""
    wanted = [(mode, a.final_split, a.episodes) for mode in a.final_exec]
    if a.eval_at:
        wanted.append((a.probe_exec, "id", a.probe_episodes))
    if a.fit_probe and a.final_exec:
        wanted.append((a.final_exec[0], "id", a.fit_probe))
    jobs = {}
    for mode, split, episodes in wanted:
        # ID and OOD share the world count (and so the program); --split train as well
        jobs.setdefault((mode, min(episodes, a.eval_batch)), ("id" if split == "all" else split,
                                                               episodes))
    procs = []
    for (mode, worlds), (split, episodes) in jobs.items():
        cmd = _eval_cmd(a, train_dir, step, split, episodes, mode, None, references=False)
        _log(f"warm: compiling the {mode} rollout ({worlds} worlds) beside training, from "
             f"checkpoint {step}")
        logf = open(sdir / f"warm_{mode.replace(':', '')}_{worlds}.log", "w")
        procs.append(subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=logf,
                                      stderr=subprocess.STDOUT))
        logf.close()  # the child has its own descriptor
    return procs


def _finish_warm(procs: list[subprocess.Popen], deadline: float | None) -> None:
    """Let warm compiles still running finish (the evaluation would compile the same program),
    up to the deadline; stopped there."""
    for proc in procs:
        left = _time_left(deadline)
        try:
            proc.wait(timeout=None if left is None else max(left, 1.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _evaluate(a, train_dir: Path, step: int, split: str, episodes: int, exec_mode: str,
              out: Path, references: bool, seconds: float | None = None,
              sweep: int = 0) -> dict:
    cmd = _eval_cmd(a, train_dir, step, split, episodes, exec_mode, out, references)
    if sweep:
        cmd += ["--sweep", str(sweep)]
    t0 = time.time()
    _log(f"evaluate step {step} {split} x{episodes} {exec_mode}")
    with open(out.parent / f"{out.name}.log", "w") as logf:
        rc = run_until(cmd, logf, seconds)
    wall = time.time() - t0
    row = {"step": step, "split": split, "episodes": episodes, "exec": exec_mode, "rc": rc,
           "wall_s": round(wall, 1)}
    doc_path = out / "eval.json"
    if rc is None:
        row["cut_by_deadline"] = True
        _log(f"  evaluate stopped at the deadline after {wall:.0f} s; see {out}.log")
        return row
    if rc != 0 or not doc_path.exists():
        _log(f"  evaluate failed (rc {rc}); see {out}.log")
        return row
    doc = json.loads(doc_path.read_text())
    for name, summ in doc["summaries"].items():
        key = REFERENCE_ROWS.get(name, "policy")
        row[key] = {s: {k: summ[s][k] for k in ("episodes", "score", "score_sd", "success",
                                                "histogram", "failures", "time_to_stage_s",
                                                "clamp_episodes", "arm_clamp_episodes",
                                                "clamp_episodes_by_joint",
                                                "link_contact_episodes")
                        if k in summ[s]} for s in summ}
    if doc.get("sweep_dxdz"):
        row["sweep"] = _sweep_row(doc)
    pol = row.get("policy", {})
    brief = ", ".join(f"{s} success {100 * v['success']['value']:.1f}% "
                      f"[{100 * v['success']['lo']:.1f}, {100 * v['success']['hi']:.1f}] "
                      f"score {v['score']['value']:.2f} (n={v['episodes']})"
                      for s, v in pol.items())
    _log(f"  step {step} {exec_mode}: {brief} ({wall:.0f} s)")
    return row


def _sweep_row(doc: dict) -> dict:
    """The policy's per-episode sweep results, compact: offsets, success, score and the scene
    (the sweep repeats the same scenes in every (dx, dz) cell: they are the clusters)."""
    dxdz = [[round(dx, 4), round(dz, 4)] for dx, dz in doc["sweep_dxdz"]]
    name = next(n for n in doc["episodes"] if n not in REFERENCE_ROWS)
    ep = doc["episodes"][name]["sweep"]
    per_cell = len(dxdz) // len({tuple(c) for c in dxdz})  # dx-major, then dz, then scene
    return {"dxdz": dxdz,
            "success": [bool(v) for v in ep["success"]], "score": [int(v) for v in ep["score"]],
            "scene": [i % per_cell for i in range(len(dxdz))]}


def _write_file(what: str, cmd: list[str], out: Path) -> dict:
    """Run a jaxact CLI that writes `out`; its row for stage.json (rc, seconds, size, last lines)."""
    t0 = time.time()
    done = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True)
    row = {"path": out.name, "rc": done.returncode, "wall_s": round(time.time() - t0, 1),
           "printed": (done.stdout + done.stderr).strip().splitlines()[-4:]}
    if done.returncode == 0 and out.exists():
        row["bytes"] = out.stat().st_size
    _log(f"{what}: rc {done.returncode}, {row.get('bytes', 0) / 1e6:.1f} MB ({row['wall_s']:.0f} s)")
    return row


def _export_bf16(train_dir: Path, step: int, exec_mode: str, out: Path) -> dict:
    """`python -m jaxact.export --weights-dtype bfloat16` of the final checkpoint: the stage's
    policy as a numpy-only file half the float32 size (what a job without limits keeps)."""
    return _write_file("export", [
        sys.executable, "-m", "jaxact.export", "--checkpoint", str(train_dir), "--step",
        str(step), "--exec", exec_mode, "--weights-dtype", "bfloat16", "--out", str(out)], out)


def _weights_bf16(train_dir: Path, step: int, out: Path) -> dict:
    """`python -m jaxact.checkpoint weights` of the last step, written as soon as training ends
    (before any evaluation): the run's result survives a job killed during its evaluations, and
    `--train-arg=--init-from` or `jaxact.evaluate --checkpoint FILE` take it elsewhere."""
    return _write_file("weights", [
        sys.executable, "-m", "jaxact.checkpoint", "weights", str(train_dir), "--step", str(step),
        "--dtype", "bfloat16", "--out", str(out)], out)


def _train_summary(train_dir: Path) -> dict:
    rows = []
    mpath = train_dir / "metrics.jsonl"
    if mpath.exists():
        rows = [json.loads(line) for line in mpath.read_text().splitlines() if line.strip()]
    out = {"logged": len(rows)}
    if rows:
        last = rows[-1]
        out["last"] = last
        out["loss_curve"] = [[r["step"], round(float(r["loss"]), 5)] for r in rows]
        rates = [r["samples_per_s"] for r in rows[1:] if "samples_per_s" in r]
        if rates:
            rates.sort()
            out["median_samples_per_s"] = rates[len(rates) // 2]
    return out


def _check_stage_args(a) -> None:
    """The stage's own numbers and the dataset, before anything is started or written (the
    trainer and evaluator check the rest of their flags themselves)."""
    for flag, value in (("--steps", a.steps), ("--ckpt-every", a.ckpt_every),
                        ("--probe-episodes", a.probe_episodes), ("--episodes", a.episodes),
                        ("--eval-batch", a.eval_batch)):
        if value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")
    for flag, value in (("--fit-probe", a.fit_probe), ("--sweep", a.sweep)):
        if value < 0:
            raise ValueError(f"{flag} must be >= 0 (0: off), got {value}")
    if not (ROOT / a.dataset / "CURRENT").exists():
        raise ValueError(f"--dataset {a.dataset}: not a jaxact dataset (no CURRENT file)")


def arm_name(encoding: str, variant: str = "") -> str:
    """A study arm: an encoding, or an encoding trained another way (an ablation)."""
    return f"{encoding}+{variant}" if variant else encoding


def precompile(a) -> int:
    """Compile the stage's training programs (the batch program and the train step) into the
    persistent compilation cache from another dataset of the same recipe, e.g. a few episodes
    carried to a GPU host, while the stage's own dataset is still being collected there.
    Their programs depend on the recipe's shapes and the renderer, not on the data (the
    statistics are traced arguments), so the stage's trainer then loads them from the cache.
    Runs the stage's own jaxact.train command on that dataset for one step, in a temporary
    directory it removes; writes nothing of the stage."""
    import tempfile  # noqa: PLC0415

    if not (Path(a.precompile_on) / "CURRENT").exists():
        raise ValueError(f"--precompile-on {a.precompile_on}: not a jaxact dataset (no CURRENT "
                         "file)")
    with tempfile.TemporaryDirectory(prefix="jaxact_precompile_") as tmp:
        cmd = _train_cmd(a, Path(tmp) / "train")
        # the same flags with another dataset, one step, no checkpoint before its end
        cmd += ["--dataset", str(Path(a.precompile_on).absolute()), "--steps", "1"]
        _log("precompile: " + " ".join(cmd[2:]))
        t0 = time.time()
        with open(Path(tmp) / "train.log", "w") as logf:
            rc = run_until(cmd, logf, None)
        text = (Path(tmp) / "train.log").read_text()
    first = [ln for ln in text.splitlines() if "compiled and ran the first step" in ln]
    _log(f"precompile: rc {rc} after {time.time() - t0:.0f} s"
         + (f" ({first[-1].split('jaxact.train: ')[-1]})" if first else ""))
    if rc != 0:
        print(text[-3000:], flush=True)
    return 0 if rc == 0 else 1


def stage(a) -> int:
    if getattr(a, "precompile_on", ""):
        return precompile(a)
    name = f"{arm_name(a.encoding, getattr(a, 'variant', ''))}_s{a.seed}"
    sdir = Path(a.out) / name
    result = sdir / "stage.json"
    if result.exists() and not a.force:
        _log(f"{result} exists: stage done (--force to redo)")
        return 0
    _check_stage_args(a)
    made = next((d for d in reversed([sdir, *sdir.parents]) if not d.exists()), None)
    sdir.mkdir(parents=True, exist_ok=True)
    train_dir = sdir / "train"
    t0 = time.time()
    deadline = t0 + a.deadline_s if a.deadline_s else None
    cmd = _train_cmd(a, train_dir)
    _log("train: " + " ".join(cmd[2:]))
    tlog = open(sdir / "train.log", "a")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=tlog, stderr=subprocess.STDOUT)
    # When the trainer really exited: the loop below may be inside a probe's evaluation then.
    exited_at: list[float] = []
    threading.Thread(target=lambda: (proc.wait(), exited_at.append(time.time())),
                     daemon=True).start()
    probes = sorted({s for s in a.eval_at if 0 < s < a.steps})
    evals, pending = [], list(probes)
    cut = threading.Event()

    def stop_training():  # jaxact.train saves a checkpoint on SIGTERM and exits; that step is
        if proc.poll() is None:  # then evaluated as the last (recorded as cut short)
            _log(f"train budget {a.train_budget_s:.0f} s spent: SIGTERM to the trainer")
            cut.set()
            proc.send_signal(signal.SIGTERM)

    timer = threading.Timer(a.train_budget_s, stop_training) if a.train_budget_s else None
    if timer:
        timer.daemon = True
        timer.start()
    warm: list[subprocess.Popen] | None = None if a.warm_eval else []
    try:
        while True:
            done = _done_steps(train_dir)
            if warm is None and done and (a.final_exec or pending):
                warm = _warm_evaluations(a, train_dir, min(done), sdir)
            if pending and pending[0] in done:
                s = pending.pop(0)
                if deadline and time.time() > deadline - a.final_reserve_s:
                    _log(f"skip the step-{s} probe: the deadline is near")
                    continue
                evals.append(_evaluate(a, train_dir, s, "id", a.probe_episodes, a.probe_exec,
                                       sdir / f"eval_{s}", references=False,
                                       seconds=_time_left(deadline)))
                continue
            if proc.poll() is not None:
                break
            time.sleep(3)
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()
        for w in warm or []:
            w.kill()
        raise
    rc = proc.wait()
    if timer:
        timer.cancel()
    tlog.close()
    seen = time.time()
    train_wall = (exited_at[0] if exited_at else seen) - t0
    _log(f"train exited rc {rc} after {train_wall:.0f} s"
         + (f" (seen {seen - t0 - train_wall:.0f} s later: a probe was running)"
            if seen - t0 - train_wall > 5 else "")
         + f"; checkpoints {sorted(_done_steps(train_dir))}")
    if rc == 2 and not _done_steps(train_dir):  # the trainer refused its configuration
        lines = (sdir / "train.log").read_text().strip().splitlines()
        if made is not None:  # a refused run leaves nothing: remove what this stage made
            shutil.rmtree(made, ignore_errors=True)
        raise ValueError(lines[-1] if lines else "jaxact.train refused the configuration")
    have = _done_steps(train_dir)
    final = a.steps if a.steps in have else (max(have) if cut.is_set() and have else None)
    weights = None
    if final is not None and a.weights_out:
        wpath = Path(a.weights_out)  # relative: inside the stage's directory (one per stage)
        weights = _weights_bf16(train_dir, final, wpath if wpath.is_absolute() else sdir / wpath)
    if warm:
        t_warm = time.time()
        _finish_warm(warm, deadline)
        if time.time() - t_warm > 1:
            _log(f"warm: waited {time.time() - t_warm:.0f} s for the rollouts' compilation")
    if final is not None and not a.final_exec:
        _log(f"no final evaluation of step {final} (--final-exec with no modes)")
    if final is not None and a.final_exec:
        # The first mode always; then the fit probe (it reuses the first mode's compiled
        # rollout, so it is cheap), then the other modes, each skipped near the deadline.
        jobs = [(a.final_split, a.episodes, a.final_exec[0])]
        if a.fit_probe:
            jobs.append(("train", a.fit_probe, a.final_exec[0]))
        jobs += [(a.final_split, a.episodes, mode) for mode in a.final_exec[1:]]
        for i, (split, episodes, mode) in enumerate(jobs):
            fit = split == "train"  # --final-split is never "train"
            if deadline and i > 0 and time.time() > deadline - a.final_reserve_s:
                _log(f"skip {'the fit probe (--split train)' if fit else f'the final {mode} evaluation'}:"
                     " the deadline is near")
                continue
            evals.append(_evaluate(a, train_dir, final, split, episodes, mode,
                                   sdir / ("final_train" if fit else f"final_{mode.replace(':', '')}"),
                                   references=a.references and i == 0,
                                   seconds=_time_left(deadline),
                                   sweep=a.sweep if i == 0 else 0))
    exported = None
    if final is not None and a.export:  # the stage's small result: the numpy-only policy
        if deadline and time.time() > deadline - a.final_reserve_s / 2:
            _log("skip the bfloat16 export: the deadline is near")
        else:
            exported = _export_bf16(train_dir, final, (a.final_exec or [a.probe_exec])[0],
                                    sdir / "policy_bf16.npz")
    ckmeta = {}
    if final is not None:
        from jaxact import checkpoint as ck  # noqa: PLC0415  (jax import only when needed)
        meta = ck.Checkpointer(train_dir).read_meta(final)
        ckmeta = {"state_checksum": meta.get("state_checksum"), "step": final}
    doc = {
        "schema_version": STAGE_SCHEMA, "encoding": a.encoding, "seed": a.seed,
        "variant": getattr(a, "variant", ""),
        "dataset": a.dataset, "preset": a.preset, "steps": a.steps, "image_size": a.image_size,
        "precision": a.precision, "train_rc": rc, "train_wall_s": round(train_wall, 1),
        "cut_short_at": final if cut.is_set() else None,
        "train": _train_summary(train_dir), "checkpoint": ckmeta, "evals": evals,
        "export": exported, "weights": weights,
        "wall_s": round(time.time() - t0, 1), "args": {k: v for k, v in vars(a).items()
                                                        if k != "func"},
    }
    if final is None:
        _log(f"the final checkpoint (step {a.steps}) is missing: stage.json not written, "
             f"rerun to resume; partial figures in {sdir / 'stage.partial.json'}")
        _atomic_json(sdir / "stage.partial.json", doc)
        return 1
    _atomic_json(result, doc)
    _log(f"wrote {result} ({doc['wall_s']:.0f} s)")
    return 0


# ----------------------------------------------------------------------------------- report

# The paper's Tables I and II (real robot, ~40 episodes per policy; Abs/Abs halted OOD).
PAPER_SCORE = {"abs": {"id": (0.75, 1.25), "ood": (0.00, 0.00), "total": (0.38, 0.99)},
               "eps": {"id": (3.30, 0.80), "ood": (2.94, 0.85), "total": (3.12, 0.83)},
               "chunk": {"id": (2.25, 1.52), "ood": (2.56, 0.96), "total": (2.41, 1.29)}}
PAPER_SUCCESS = {"abs": {"id": 0.05, "ood": 0.0, "total": 0.025},
                 "eps": {"id": 0.50, "ood": 0.25, "total": 0.375},
                 "chunk": {"id": 0.20, "ood": 0.20, "total": 0.20}}
SPLIT_ORDER = ("id", "ood", "total")


def _final_row(doc: dict, exec_mode: str | None = None) -> dict | None:
    """The stage's evaluation of its last checkpoint (in `exec_mode`, default the first)."""
    last = doc["checkpoint"].get("step")
    final_split = doc["args"].get("final_split", "all")
    rows = [e for e in doc["evals"] if e["step"] == last and e.get("rc") == 0
            and "policy" in e and e["split"] == final_split]
    if exec_mode:
        rows = [e for e in rows if e["exec"] == exec_mode]
    return rows[0] if rows else None


def _pooled(cells: list[dict]) -> tuple[int, float, float]:
    """(episodes, mean, SD) of the union of per-seed episode sets from their n, mean and SD."""
    n = sum(c["episodes"] for c in cells)
    if n == 0:
        return 0, float("nan"), float("nan")
    mean = sum(c["episodes"] * c["score"]["value"] for c in cells) / n
    ss = sum((c["episodes"] - 1) * c["score_sd"] ** 2 + c["episodes"] * (c["score"]["value"] - mean) ** 2
             for c in cells)
    return n, mean, (ss / (n - 1)) ** 0.5 if n > 1 else 0.0


def _seed_interval(values: list[float]) -> tuple[float, float, float]:
    """Mean over training seeds with a 95% t-interval (nan bounds with one seed)."""
    import numpy as np
    from scipy import stats

    v = np.asarray(values, float)
    m = float(v.mean())
    if len(v) < 2:
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
    return m, m - h, m + h


def collect_results(out: Path, exec_mode: str | None = None) -> dict:
    """{encoding: {"seeds": [...], split: {...}}} from every stage.json under `out`."""
    res: dict = {}
    for path in sorted(out.glob("*_s*/stage.json")):
        doc = json.loads(path.read_text())
        row = _final_row(doc, exec_mode)
        if row is None:
            continue
        enc = res.setdefault(arm_name(doc["encoding"], doc.get("variant", "")),
                             {"seeds": [], "rows": [], "probes": [], "sweeps": []})
        enc["seeds"].append(doc["seed"])
        if row.get("sweep"):
            enc["sweeps"].append(row["sweep"])
        enc["rows"].append(row["policy"])
        enc["probes"].append([(e["step"], e["policy"]["id"]["success"]["value"])
                              for e in doc["evals"] if e.get("rc") == 0 and "policy" in e
                              and "id" in e["policy"] and e["exec"] == row["exec"]])
        enc["exec"] = row["exec"]
        for ref in REFERENCE_ROWS.values():
            if ref in row:
                res.setdefault("_" + ref, row[ref])
    for name, enc in res.items():
        if name.startswith("_"):
            continue
        if enc["sweeps"]:
            enc["sweep"] = pooled_sweep(enc["sweeps"])
        for split in SPLIT_ORDER:
            cells = [r[split] for r in enc["rows"] if split in r]
            if not cells:
                continue
            n, mean, sd = _pooled(cells)
            succ = [c["success"]["value"] for c in cells]
            enc[split] = {
                "episodes": n, "score_mean": mean, "score_sd": sd,
                "score_seeds": _seed_interval([c["score"]["value"] for c in cells]),
                "success_seeds": _seed_interval(succ),
                "success": sum(c["episodes"] * c["success"]["value"] for c in cells) / n,
            }
            if all("histogram" in c for c in cells):
                enc[split]["histogram"] = [sum(c["histogram"][k] for c in cells) for k in range(5)]
            for key, field in DANGER_FIELDS:
                if all(field in c for c in cells):  # a fraction of every seed's episodes
                    enc[split][key] = sum(c["episodes"] * c[field]["value"] for c in cells) / n
    return res


def pooled_sweep(sweeps: list[dict]) -> dict:
    """{"dx": {offset: interval dict}, "dz": {...}}: success at each start offset along one
    axis, pooled over the other axis and over the seeds' stages; 95% interval from resampling
    scenes (one scene's episodes at every offset and seed form a cluster: the stages evaluate
    the same scenes)."""
    import numpy as np

    from jaxact import intervals

    dxdz = np.concatenate([np.asarray(s["dxdz"], float) for s in sweeps])
    success = np.concatenate([np.asarray(s["success"], float) for s in sweeps])
    scene = np.concatenate([np.asarray(s["scene"]) for s in sweeps])
    out = {}
    for axis, name in ((0, "dx"), (1, "dz")):
        out[name] = {}
        for v in sorted(set(dxdz[:, axis].tolist())):
            m = dxdz[:, axis] == v
            out[name][v] = intervals.cluster_bootstrap(success[m], scene[m]).to_dict()
    return out


def _sweep_tables(res: dict, encs: list[str]) -> list[str]:
    arms = [e for e in encs if "sweep" in res[e]]
    if not arms:
        return []
    lines = ["Success against the carriage's start offset (`jaxact.evaluate --sweep`: the same ID "
             "scenes started at every offset from the training distribution's centre), pooled "
             "over the other axis and the seeds; 95% interval over scenes", ""]
    for axis, title in (("dx", "dx (X rail, cm)"), ("dz", "dz (Z rail, cm)")):
        values = sorted({v for e in arms for v in res[e]["sweep"][axis]})
        lines += [f"| {title} | " + " | ".join(arms) + " |", "|---|" + "---|" * len(arms)]
        for v in values:
            cells = []
            for e in arms:
                c = res[e]["sweep"][axis].get(v)
                cells.append("-" if c is None else f"{_fmt_pct(c['value'])} [{_fmt_pct(c['lo'])}, "
                             f"{_fmt_pct(c['hi'])}] (n={c['n']})")
            lines.append(f"| {100 * v:+.0f} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def sweep_plot(path: Path, res: dict) -> bool:
    """Success against the start offset along X and along Z, one line per arm (False: no arm
    has a sweep)."""
    arms = [e for e in _arms(res) if "sweep" in res[e]]
    if not arms:
        return False
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for ax, axis, label in zip(axes, ("dx", "dz"), ("X", "Z")):
        for e in arms:
            cells = res[e]["sweep"][axis]
            xs = sorted(cells)
            v = [cells[x]["value"] for x in xs]
            err = [[cells[x]["value"] - cells[x]["lo"] for x in xs],
                   [cells[x]["hi"] - cells[x]["value"] for x in xs]]
            ax.errorbar([100 * x for x in xs], v, yerr=err, marker="o", capsize=3, label=e)
        ax.set_xlabel(f"start offset along the {label} rail (cm)")
    axes[0].set_ylabel("success (95% CI over scenes)")
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    save_figure(fig, path, dpi=120)
    return True


# The report's failure and "dangerous movement" columns: (key in collect_results' split rows,
# evaluate's summary field). The rails-or-arm clamps are the safety envelope stopping a motion;
# the gripper's alone are mostly an empty hand reopening (RESULTS.md, 2026-12-24).
DANGER_FIELDS = (("arm_clamped", "arm_clamp_episodes"), ("clamped", "clamp_episodes"),
                 ("shelf_contact", "link_contact_episodes"))


def _fmt_pct(x: float) -> str:
    return "n/a" if x != x else f"{100 * x:.1f}%"


def _score_cell(r: dict, n_seeds: int) -> str:
    _, lo, hi = r["score_seeds"]
    ci = "" if lo != lo else f" [{lo:.2f}, {hi:.2f}]"
    seeds = "1 seed" if n_seeds == 1 else f"{n_seeds} seeds"
    return f"{r['score_mean']:.2f} +- {r['score_sd']:.2f}{ci} (n={r['episodes']}, {seeds})"


def _success_cell(r: dict, n_seeds: int) -> str:
    _, lo, hi = r["success_seeds"]
    ci = "" if lo != lo else f" [{_fmt_pct(lo)}, {_fmt_pct(hi)}]"
    return f"{_fmt_pct(r['success'])}{ci} (n={r['episodes']})"


def _table(res: dict, encs: list[str], cell, paper: dict, paper_fmt) -> list[str]:
    """One markdown table: a row per split, (sim, paper) columns per encoding."""
    lines = ["| split | " + " | ".join(f"{e} (sim) | {e} (paper)" for e in encs) + " |",
             "|---|" + "---|---|" * len(encs)]
    for split in SPLIT_ORDER:
        cells = []
        for e in encs:
            r = res[e].get(split)
            cells.append("n/a" if r is None else cell(r, len(res[e]["seeds"])))
            ref = paper.get(e, {}).get(split)
            cells.append("-" if ref is None else paper_fmt(ref))
        lines.append(f"| {split} | " + " | ".join(cells) + " |")
    return lines


def _arms(res: dict) -> list[str]:
    """The encodings in the paper's order, then the ablation arms."""
    return [e for e in ENCODINGS if e in res] + sorted(k for k in res if "+" in k)


def format_report(res: dict) -> str:
    encs = _arms(res)
    lines = ["Table I: score (mean +- SD over every episode of every seed); [95% interval of the "
             "mean over training seeds]; paper (real robot) beside", ""]
    lines += _table(res, encs, _score_cell, PAPER_SCORE, lambda pm: f"{pm[0]:.2f} +- {pm[1]:.2f}")
    lines += ["", "Table II: full success (pooled); [95% interval over training seeds]; per-seed "
              "95% intervals over layouts below", ""]
    lines += _table(res, encs, _success_cell, PAPER_SUCCESS, _fmt_pct)
    lines.append("")
    for e in encs:
        r = res[e]
        per_seed = "; ".join(
            f"seed {s}: " + ", ".join(
                f"{sp} {_fmt_pct(c['value'])} [{_fmt_pct(c['lo'])}, {_fmt_pct(c['hi'])}]"
                for sp, c in zip(("id", "ood"), [row[sp]["success"] for sp in ("id", "ood")
                                                  if sp in row]))
            for s, row in zip(r["seeds"], r["rows"]))
        change = ""
        if "id" in r and "ood" in r and r["id"]["score_mean"] > 0:
            change = (f"; ID->OOD score change "
                      f"{100 * (r['ood']['score_mean'] / r['id']['score_mean'] - 1):+.0f}%")
        lines.append(f"- {e} ({r['exec']}): {per_seed}{change}")
        probes = "; ".join(", ".join(f"{st}: {_fmt_pct(v)}" for st, v in pr) for pr in r["probes"])
        lines.append(f"  ID success by training step: {probes}")
    lines += ["", "Failures and dangerous movements, pooled over seeds: the score histogram (a "
              "failed episode stopped at the stage of its score), the share of episodes in which "
              "the safety envelope clamped a rail or arm target / any target (the gripper's "
              "included), and those with an arm link inside shelf geometry", "",
              "| arm | split | scores 0/1/2/3/4 | rails or arm clamped | any joint clamped | "
              "arm link in a shelf |", "|---|---|---|---|---|---|"]
    for e in encs:
        for split in SPLIT_ORDER:
            r = res[e].get(split)
            if r is None:
                continue
            hist = "/".join(map(str, r["histogram"])) if "histogram" in r else "n/a"
            cells = [_fmt_pct(r[k]) if k in r else "n/a" for k, _ in DANGER_FIELDS]
            lines.append(f"| {e} | {split} | {hist} | " + " | ".join(cells) + " |")
    lines.append("")
    lines += _sweep_tables(res, encs)
    titles = {"expert": "scripted expert (the ceiling)", "hold": "hold the start pose (the floor)",
              "replay": "nearest demonstration replayed open-loop in the eps frame"}
    for ref, title in titles.items():
        if "_" + ref in res:
            ex = res["_" + ref]
            lines.append(f"- {title}, same layouts: " + ", ".join(
                f"{sp} success {_fmt_pct(ex[sp]['success']['value'])} score "
                f"{ex[sp]['score']['value']:.2f} (n={ex[sp]['episodes']})"
                for sp in ("id", "ood") if sp in ex))
    return "\n".join(lines)


def bar_plot(path: Path, res: dict) -> None:
    """Fig. 5 of the paper: mean score per encoding, ID / OOD / total, SD as error bars."""
    plt = pyplot()
    encs = _arms(res)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(encs), 3.2))
    width = 0.26
    for i, split in enumerate(SPLIT_ORDER):
        xs = [j + (i - 1) * width for j in range(len(encs))]
        ys = [res[e][split]["score_mean"] if split in res[e] else 0 for e in encs]
        sd = [res[e][split]["score_sd"] if split in res[e] else 0 for e in encs]
        ax.bar(xs, ys, width, yerr=sd, capsize=3, label=split.upper() if split != "total" else "Total")
    ax.set_xticks(range(len(encs)), encs)
    ax.set_ylim(0, 4.2)
    ax.set_ylabel("score (0-4), mean +- SD")
    ax.legend(fontsize=8)
    save_figure(fig, path, dpi=120)


def report(a) -> int:
    out = Path(a.out)
    res = collect_results(out, a.exec)
    if not any(not k.startswith("_") for k in res):
        raise ValueError(f"{out}: no finished stage (*_s*/stage.json with a final evaluation)")
    text = format_report(res)
    bar_plot(out / "scores.png", res)
    doc = "# Paper study report\n\n" + text + "\n\n![scores](scores.png)\n"
    written = [out / "report.md", out / "scores.png"]
    if sweep_plot(out / "sweep.png", res):
        doc += "\n![success against the start offset](sweep.png)\n"
        written.append(out / "sweep.png")
    atomic_write_text(out / "report.md", doc)
    print(text)
    print("\nwrote " + ", ".join(str(w) for w in written))
    return 0


def run_all(a) -> int:
    """Collect (or reuse) the dataset, run every (encoding, seed) stage not done yet, report."""
    # Flags first: a refused run collects nothing.
    encodings = [e.strip() for e in a.encodings.split(",") if e.strip()]
    bad = sorted(set(encodings) - set(ENCODINGS))
    if bad:
        raise ValueError(f"--encodings: unknown {bad}; expected some of {list(ENCODINGS)}")
    devices = _parse_devices(a.devices)
    ds = ROOT / a.dataset if not Path(a.dataset).is_absolute() else Path(a.dataset)
    if (ds / "CURRENT").exists():
        _check_study_dataset(ds, a)
    else:
        cmd = [sys.executable, "-m", "sims.collect", "--episodes", str(a.demos),
               "--environments", "A,B", "--seed", str(a.data_seed), "--image-size", "0",
               "--render-size", str(a.image_size), "--batch", str(a.collect_batch),
               "--out", str(ds), "--no-progress"]
        _log("collect: " + " ".join(cmd[2:]))
        rc = subprocess.call(cmd, cwd=ROOT, env=_env())
        if rc != 0:
            _log(f"collect failed (rc {rc})")
            return rc
    jobs = [(e, s, "", []) for s in range(a.seeds) for e in encodings]
    # The ablation: eps trained with noise on s0 (the same data, seeds and budget).
    jobs += [("eps", s, f"s0noise{v:g}", [f"--s0-noise={v:g}"])
             for v in a.s0_noise_ablation for s in range(a.seeds)]
    _log(f"{len(jobs)} stages ({len(encodings)} encodings x {a.seeds} seeds"
         + (f" + eps with s0 noise {a.s0_noise_ablation} m x {a.seeds} seeds"
            if a.s0_noise_ablation else "") + "), one GPU job each")
    stages = [(f"{arm_name(enc, variant)}_s{seed}",
               argparse.Namespace(**{**vars(a), "encoding": enc, "seed": seed, "variant": variant,
                                     "train_arg": [*a.train_arg, *extra]}))
              for enc, seed, variant, extra in jobs]
    failed = run_stages(stages, devices) if devices else [
        name for name, sa in stages if stage(sa) != 0]
    if failed:
        _log(f"unfinished stages: {failed}; rerun the same command to resume them")
    report(argparse.Namespace(out=a.out, exec=None))
    return 1 if failed else 0


def _check_study_dataset(ds: Path, a) -> None:
    """A dataset already at --dataset is reused only if it is the one this run would collect:
    data/study left by another recipe (2500 demonstrations at 64x64) would otherwise be trained
    on silently, its frames resized to --image-size."""
    from jaxact.datasets.format import read_meta  # jax-free

    name, meta = read_meta(ds)
    got = (meta.get("extra") or {}).get("collect")
    if not isinstance(got, dict):
        raise ValueError(f"{ds / name / 'meta.json'}: no 'extra.collect' key: not a sims.collect "
                         f"dataset, so not one `run` would make (pass another --dataset)")
    want = {"episodes": (a.demos, "--demos"), "seed": (a.data_seed, "--data-seed"),
            "render_size": (a.image_size, "--image-size")}
    wrong = [f"{key} {got.get(key)!r} (this run: {flag} {value})"
             for key, (value, flag) in want.items() if got.get(key) != value]
    if wrong:
        raise ValueError(f"{ds}: collected with {', '.join(wrong)}; pass another --dataset "
                         f"or the flags it was made with")


def _parse_devices(text: str) -> list[str]:
    devices = [d.strip() for d in (text or "").split(",") if d.strip()]
    bad = [d for d in devices if not d.isdigit()]
    if bad:
        raise ValueError(f"--devices {text!r}: expected accelerator indices like 0,1,2,3 "
                         f"(repeat one, 0,0, to run two stages on it at once), got {bad}")
    return devices


def run_stages(stages: list[tuple[str, argparse.Namespace]], devices: list[str],
               run_stage=None) -> list[str]:
    """Run `stages` (name, stage args) at once, one per entry of `devices` (an accelerator
    index, each stage's subprocesses seeing only it), starting the next stage on whichever
    slot frees first, in the order given. The names of the stages that did not finish."""
    run_stage = run_stage or stage
    free: queue.Queue[str] = queue.Queue()
    for d in devices:
        free.put(d)
    failed, lock = [], threading.Lock()

    def one(name: str, sa: argparse.Namespace) -> None:
        device = free.get()
        _WORKER.device, _WORKER.tag = device, f" {name}@{device}"
        try:
            ok = run_stage(sa) == 0
        except Exception as e:  # noqa: BLE001  (one stage's error must not stop the others)
            _log(f"stage failed: {e}")
            ok = False
        finally:
            _WORKER.device, _WORKER.tag = None, ""
            free.put(device)
        if not ok:
            with lock:
                failed.append(name)

    with ThreadPoolExecutor(max_workers=len(devices)) as pool:
        for f in [pool.submit(one, name, sa) for name, sa in stages]:
            f.result()
    return [name for name, _ in stages if name in failed]


def _add_stage_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default="data/study", help="the native dataset to train on")
    p.add_argument("--out", default="runs/paper_study")
    p.add_argument("--preset", default="sim")
    # The pilot's recipe (benchmarks/RESULTS.md, issue 17): batch 512, cosine 2e-4 -> 2e-5 after
    # a 1000-step warm-up, bf16, whole chunks (chunk:50 beat chunk:10 on its own layouts).
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--ckpt-every", type=int, default=4000)
    p.add_argument("--log-every", type=int, default=200)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--precision", default="bf16")
    p.add_argument("--batch-size", type=int, default=512, help="0: the preset's")
    p.add_argument("--lr", type=float, default=2e-4, help="peak learning rate (0: the preset's)")
    p.add_argument("--lr-end", type=float, default=2e-5,
                   help="learning rate at the end of the cosine decay (0: the preset's)")
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--decay-to-end", action=argparse.BooleanOptionalAction, default=True,
                   help="cosine decay over this job's steps (default on)")
    p.add_argument("--eval-at", type=int, nargs="*", default=[],
                   help="probe these checkpoint steps on ID layouts while training runs")
    p.add_argument("--probe-episodes", type=int, default=256)
    p.add_argument("--probe-exec", default="chunk:50")
    p.add_argument("--episodes", type=int, default=2000, help="final evaluation, per split")
    p.add_argument("--final-split", default="all", choices=("id", "ood", "all"))
    p.add_argument("--final-exec", nargs="*", default=["chunk:50"],
                   help="execution modes of the final evaluation, the first one also for the fit "
                        "probe and the export (none: train only, e.g. a call whose weights "
                        "continue elsewhere)")
    p.add_argument("--fit-probe", type=int, default=0,
                   help="after the first final evaluation, also evaluate the last checkpoint on "
                        "up to this many of its own training demonstrations (jaxact.evaluate "
                        "--split train, the first --final-exec mode): does it fit its data, or "
                        "fail to generalize? (0: off; skipped when the deadline is near)")
    p.add_argument("--sweep", type=int, default=16,
                   help="with the first final evaluation, success against the carriage's start "
                        "offset (jaxact.evaluate --sweep N: N ID scenes at each of 9 dx x 5 dz "
                        "offsets, |dx| to 20 cm, |dz| to 8 cm; the paper's central claim); 0: off")
    p.add_argument("--eval-batch", type=int, default=1024)
    p.add_argument("--eval-seed", type=int, default=0, help="layouts of every evaluation")
    p.add_argument("--references", action=argparse.BooleanOptionalAction, default=True,
                   help="beside the first final evaluation: the scripted expert (the ceiling), "
                        "holding the start pose (the floor) and the nearest demonstration "
                        "replayed open-loop")
    p.add_argument("--deadline-s", type=float, default=0.0,
                   help="wall-clock budget of the job: later probes and extra final modes "
                        "are skipped to keep it, and an evaluation still running near it is "
                        "stopped (recorded as cut_by_deadline) so stage.json is written (0: none)")
    p.add_argument("--final-reserve-s", type=float, default=120.0)
    p.add_argument("--train-budget-s", type=float, default=0.0,
                   help="stop training (SIGTERM: it checkpoints) after this many seconds and "
                        "evaluate the step it reached as the last (a pilot's guard; 0: off)")
    p.add_argument("--train-arg", action="append", default=[],
                   help="extra argument for jaxact.train (repeatable, e.g. --train-arg=--lr=3e-4)")
    p.add_argument("--warm-eval", action=argparse.BooleanOptionalAction, default=True,
                   help="compile the evaluations' rollouts beside training, from its first "
                        "checkpoint (jaxact.evaluate --compile-only), so they start at once")
    p.add_argument("--eval-arg", action="append", default=[],
                   help="extra argument for jaxact.evaluate (repeatable)")
    p.add_argument("--weights-out", default="",
                   help="also write the last step's bfloat16 weights (jaxact.checkpoint weights) "
                        "to this file (a relative path: inside the stage's directory) as soon as "
                        "training ends, before any evaluation")
    p.add_argument("--export", action=argparse.BooleanOptionalAction, default=True,
                   help="the bfloat16 numpy-only export of the final step (policy_bf16.npz)")
    p.add_argument("--force", action="store_true", help="redo a finished stage")


def main(argv=None) -> int:
    p = OneLineParser(prog="python benchmarks/paper_study.py",
                      description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    ps = sub.add_parser("stage", help="train + evaluate one (encoding, seed): one GPU job")
    ps.add_argument("--encoding", default="eps", choices=ENCODINGS)
    ps.add_argument("--seed", type=int, default=0)
    ps.add_argument("--variant", default="", help="name of an ablation arm (its stage directory "
                    "is ENCODING+VARIANT_sSEED; pass its training change with --train-arg)")
    ps.add_argument("--precompile-on", default="", metavar="DATASET",
                    help="only compile this stage's training programs into the compilation "
                         "cache, from DATASET (another dataset of the same recipe, e.g. a few "
                         "episodes), for one step; the stage itself is not run")
    _add_stage_flags(ps)
    ps.set_defaults(func=stage)
    pa = sub.add_parser("run", help="the whole study: collect, every stage, report (resumes)")
    pa.add_argument("--encodings", default="abs,eps,chunk,statefree")
    pa.add_argument("--seeds", type=int, default=3, help="training seeds per encoding")
    # The recipe that passed the pilot's gate (benchmarks/RESULTS.md, 2026-12-25): eps on 5000
    # demonstrations drawn at 96x96 reached 58.6% [54.3, 62.7] ID success; at 64x64 46.5%.
    pa.add_argument("--demos", type=int, default=5000, help="expert demonstrations to collect")
    pa.add_argument("--data-seed", type=int, default=0)
    pa.add_argument("--collect-batch", type=int, default=512)
    pa.add_argument("--s0-noise-ablation", type=float, nargs="*", default=[],
                    help="also train eps with this s0 noise (m; jaxact.train --s0-noise) for "
                         "every seed: the ablation arm(s) eps+s0noiseV")
    pa.add_argument("--devices", default="",
                    help="run stages at once, one per listed accelerator (CUDA_VISIBLE_DEVICES "
                         "of its subprocesses): 0,1,...,7 on an 8-GPU host; a repeated index "
                         "shares that accelerator (default: one stage after another)")
    _add_stage_flags(pa)
    pa.set_defaults(func=run_all, image_size=96, dataset="data/study5000r96")
    pr = sub.add_parser("report", help="Tables I/II, plots and report.md from finished stages")
    pr.add_argument("--out", default="runs/paper_study")
    pr.add_argument("--exec", default=None, help="which final evaluation (default: the first)")
    pr.set_defaults(func=report)
    a = p.parse_args(argv)
    try:
        return a.func(a)
    except (ValueError, FileNotFoundError) as e:
        print(f"paper_study: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
