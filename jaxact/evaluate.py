"""`python -m jaxact.evaluate`: a checkpoint in thousands of simulated episodes, scored like the
paper (0-4 rubric; Table I = score mean +- SD, Table II = success), in and out of distribution.

    python -m jaxact.evaluate --checkpoint runs/quickstart --episodes 32
    python -m jaxact.evaluate --checkpoint runs/x --split ood --ood cabinet --episodes 2000
    python -m jaxact.evaluate --checkpoint runs/eps --compare runs/abs runs/chunk --episodes 2000

Layouts: `--grid random` (the primary table) draws independent layouts of environment B (the
paper evaluates in B) from the split's distribution; `--grid paper` is a paper-style grid (36 X
slots per level). OOD factors: `--ood levels|cabinet|bottle|all`. `--sweep N` adds success
against the carriage's start offset (N episodes per (dx, dz) cell; the paper's central claim).
Every figure over sampled episodes is printed with its episode count and a 95% interval
bootstrapped over layouts as clusters (jaxact.intervals). The scripted expert's row on the same
layouts is the ceiling.

Writes into --out (default <checkpoint>/eval): config.json (the resolved config), eval.json
(schema version, manifest, per-episode results), heatmap.png (mean score over the carriage's
X x Z), sweep.png, compare.png (a Fig. 5-style bar plot) and videos/*.mp4 of the best and worst
episodes (replayed from their recorded qpos). Batches of results land in parts/ as they finish
(atomically), so a killed evaluation resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import jaxact  # noqa: F401  (XLA flags before jax)
from jaxact import intervals
from jaxact._files import atomic_target, atomic_write, atomic_write_text
from jaxact.config import _f, add_dataclass_flags, with_defaults
from jaxact.plots import pyplot, save_figure

EVAL_SCHEMA = 1
SPLITS = ("id", "ood")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    checkpoint: str = _f("runs/quickstart", "run (or checkpoints/<step>) directory, or a weights "
                         "file (python -m jaxact.checkpoint weights), to evaluate")
    step: int = _f(-1, "checkpoint step (-1: the newest intact one)")
    split: str = _f("all", "which layouts: in distribution, out of it, both, or the "
                    "checkpoint's own training demonstrations (their layouts and start poses: "
                    "can the policy redo what it was shown?)", choices=("id", "ood", "all", "train"))
    episodes: int = _f(32, "episodes per split (--grid random; --split train: at most this many "
                       "training demonstrations)")
    grid: str = _f("random", "independent random layouts, or the paper-style grid (36 X slots x "
                   "levels)", choices=("random", "paper"))
    ood: str = _f("all", "OOD factor: unseen levels, the unseen cabinet, the unseen bottle, or "
                  "any", choices=("all", "levels", "cabinet", "bottle"))
    environment: str = _f("B", "environment of the evaluation layouts", choices=("A", "B"))
    batch: int = _f(1024, "worlds rolled at once (bounds memory)")
    exec: str = _f("ensemble", "execution: temporal ensembling, or chunk:K (K actions per query)")
    latency_steps: int = _f(0, "each query's result arrives this many control steps late")
    steps: int = _f(0, "control steps per episode (0: the env's timeout)")
    seed: int = _f(0, "seed of the layouts and reset keys")
    out: str = _f("", "output directory (default: <checkpoint>/eval)")
    videos: int = _f(0, "mp4 videos of the K best and K worst episodes")
    video_size: int = _f(128, "video frame size per camera (px)")
    expert: bool = _f(True, "also score the scripted expert on the same layouts (the ceiling)")
    hold: bool = _f(False, "also score the floor: every world holds its start pose")
    replay: bool = _f(False, "also score an open-loop replay of the nearest training "
                      "demonstration in the episode-wise frame (does the policy need cameras?)")
    contacts: bool = _f(True, "count arm-link penetrations of the shelf")
    sweep: int = _f(0, "start-offset sweep: episodes per (dx, dz) cell (0: off)")
    compare: tuple = _f((), "more run directories evaluated on the same layouts and keys",
                        nargs="+")
    progress: bool = _f(True, "progress bars")
    compile_only: bool = _f(False, "compile the policies' rollouts for these layouts and exit, "
                            "writing nothing: fills JAX's persistent compilation cache (e.g. "
                            "while training runs) so the real evaluation starts at once")

    def __post_init__(self):
        from jaxact.execution import ExecMode

        object.__setattr__(self, "compare", tuple(self.compare))
        checks = [
            (self.episodes >= 1, "--episodes must be >= 1"),
            (self.batch >= 1, "--batch must be >= 1"),
            (self.latency_steps >= 0, "--latency-steps must be >= 0"),
            (self.steps >= 0, "--steps must be >= 0"),
            (self.videos >= 0 and self.video_size >= 16, "--videos >= 0 and --video-size >= 16"),
            (self.sweep >= 0, "--sweep must be >= 0"),
            (self.seed >= 0, "--seed must be >= 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        ExecMode.parse(self.exec)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["compare"] = list(self.compare)
        del d["compile_only"]  # how it ran, not what it measured (no results to tell apart)
        return d


def parse_args(argv: Sequence[str] | None = None) -> EvalConfig:
    from jaxact.config import OneLineParser

    p = OneLineParser(prog="python -m jaxact.evaluate", description=__doc__.split("\n\n")[0])
    add_dataclass_flags(p, EvalConfig, EvalConfig(), "default")
    given = vars(p.parse_args(argv))  # only the flags given (the rest are EvalConfig's defaults)
    if given.get("split") == "train" and (given.get("grid") == "paper" or "environment" in given
                                          or given.get("ood", "all") != "all"):
        raise ValueError("--split train: the layouts are the training demonstrations' own "
                         "(--grid, --environment and --ood do not apply)")
    if given.get("grid") == "paper" and "episodes" in given:
        raise ValueError(f"--episodes {given['episodes']} applies to --grid random only (the "
                         "paper grid has its own layouts per split)")
    return EvalConfig(**given)


def check_before_writing(cfg: EvalConfig) -> None:
    """What evaluate() would find wrong only after it has written into --out (or after it has
    built the simulator): a --out that is a file, a run given twice, a --latency-steps the
    policies' chunks cannot hold, a --split train whose dataset records no layouts. Reads the
    checkpoints' metadata (and that dataset's) only."""
    from jaxact import policy as policy_lib

    if cfg.out and Path(cfg.out).exists() and not Path(cfg.out).is_dir():
        raise ValueError(f"--out {cfg.out}: exists and is not a directory")
    runs = [(cfg.checkpoint, None if cfg.step < 0 else cfg.step)] + [(r, None) for r in cfg.compare]
    resolved = []
    for path, step in runs:
        if not Path(path).exists():
            raise ValueError(f"{path}: no such run or checkpoint directory")
        resolved.append(policy_lib._resolve(Path(path), step))
    dirs = [str(run) for run, _ in resolved]
    repeated = sorted({d for d in dirs if dirs.count(d) > 1})
    if repeated:
        raise ValueError(f"--compare: {repeated} given more than once (with --checkpoint): "
                         "each run is evaluated once")
    for i, ((path, _), (run, step)) in enumerate(zip(runs, resolved)):
        if not (cfg.latency_steps or (cfg.split == "train" and i == 0)):
            continue
        meta = _read_meta(run, step)
        if meta is None:
            continue  # policy.load reports it
        chunk = meta.get("act_config", {}).get("chunk")
        if cfg.latency_steps and chunk is not None and cfg.latency_steps >= int(chunk):
            raise ValueError(f"--latency-steps {cfg.latency_steps} must be < the chunk length "
                             f"{chunk} of {path} (a query's result must arrive before its "
                             "chunk has been used up)")
        if cfg.split == "train" and i == 0:
            _training_demonstrations(meta, lambda *a: None, "--split train")


def _read_meta(run: Path, step: int | None) -> dict | None:
    """A run's checkpoint metadata (its newest step unless `step`), None where unreadable."""
    from jaxact import checkpoint

    if checkpoint.is_weights_file(run):
        return checkpoint.read_weights_meta(run)
    if not (run / "checkpoints").is_dir():
        return None
    ck = checkpoint.Checkpointer(run)
    try:
        steps = ck.steps()
        return ck.read_meta(step if step is not None else steps[-1]) if steps else None
    except Exception:  # noqa: BLE001 — unreadable: policy.load reports it
        return None
    finally:
        ck.close()


# ------------------------------------------------------------------------------- layouts

def layout_sets(env, cfg: EvalConfig) -> dict[str, Any]:
    """{split: batched Layout} for the configured splits (and the sweep); --split train's layouts
    come from the checkpoint (`training_layouts`)."""
    splits = {"all": SPLITS, "train": ()}.get(cfg.split, (cfg.split,))
    out = {}
    for i, split in enumerate(splits):
        if cfg.grid == "random":
            out[split] = env.eval_layouts(cfg.seed * 1000 + i, cfg.episodes, split=split,
                                          environment=cfg.environment, ood=cfg.ood)
        else:
            out[split] = env.eval_grid(split, cfg.environment, seed=cfg.seed, ood=cfg.ood)
    if cfg.sweep:
        out["sweep"], _ = env.offset_sweep(cfg.sweep, environment=cfg.environment, seed=cfg.seed)
    return out


def layout_reset_keys(sets: dict[str, Any], seed: int) -> dict[str, Any]:
    """{split: (N, 2) reset keys} of `layout_sets`' sets: set i's worlds reset with
    `rollout.reset_keys(fold_in(PRNGKey(seed), i), N)` (recorded per episode in the manifest)."""
    import jax

    from jaxact import rollout

    base = jax.random.PRNGKey(seed)
    return {s: rollout.reset_keys(jax.random.fold_in(base, i), _count(l))
            for i, (s, l) in enumerate(sets.items())}


def _take(tree, lo, hi):
    import jax

    return jax.tree_util.tree_map(lambda x: x[lo:hi], tree)


def _count(tree) -> int:
    import jax

    return int(jax.tree_util.tree_leaves(tree)[0].shape[0])


def _pad(tree, n: int):
    """Pad a batch to n worlds (repeating the last) so every batch has one compiled shape."""
    import jax
    import jax.numpy as jnp

    m = _count(tree)
    if m == n:
        return tree
    return jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n - m, 0)]), tree)


# ------------------------------------------------------------------------------ running

def _atomic_save(path: Path, arrays: dict) -> None:
    atomic_write(path, lambda f: np.savez(f, **arrays))


FIELDS = ("score", "success", "stage_step", "steps", "upright_at_end", "clamps", "clamp_steps",
          "contact_steps", "upper_board_steps", "max_contact_depth", "diverged", "queries")


def _worlds_per_call(batch: int, n: int) -> int:
    """Worlds one compiled rollout holds for a set of n layouts at --batch `batch` (the CPU caps
    it: sims.max_worlds); every batch of the set is padded to it, so it fixes the program."""
    import sims

    return min(sims.max_worlds(batch), n)


# Flags that change no finished batch: how many worlds roll at once, which reference rows and
# videos are added (each row has parts of its own), where the files go, the progress bar.
_NOT_IN_RESULTS = ("batch", "expert", "hold", "replay", "videos", "video_size", "out", "progress")


def rollout_key(config: dict) -> dict:
    """The settings of a saved config.json that decide its results; a field newer than the
    file reads at its default (which gives the results the file's code gave)."""
    return {k: v for k, v in with_defaults(EvalConfig, config).items()
            if k not in _NOT_IN_RESULTS}


def _saved_parts(parts: Path, name: str) -> dict[int, tuple[int, Path]]:
    """The finished batches of `name` in parts/, {first episode: (end, path)}. A part names the
    episodes it holds (<name>_<lo>-<hi>.npz), so a rerun with another batch size (the GPU's
    512 worlds, then a CPU's 128) still finds them."""
    found = {}
    for path in parts.glob(f"{name}_*.npz"):
        m = re.fullmatch(rf"{re.escape(name)}_(\d+)-(\d+)\.npz", path.name)
        if m:
            found[int(m[1])] = (int(m[2]), path)
    return found


def _run_batches(name: str, fn, layouts, keys, batch: int, parts: Path, bar_desc: str,
                 progress: bool, log) -> dict[str, np.ndarray]:
    """fn(layouts, keys) -> dict of per-world arrays, over batches, each saved as it finishes
    (parts/<name>_<lo>-<hi>.npz) and reused on a rerun."""
    from tqdm import tqdm

    import sims

    n = _count(layouts)
    per_call = sims.max_worlds(batch)
    if per_call < min(batch, n):
        log(f"{bar_desc}: {per_call} worlds per batch, not {batch} (CPU: sims.CPU_MAX_WORLDS)")
    batch = _worlds_per_call(batch, n)
    saved = _saved_parts(parts, name)
    chunks = []
    bar = tqdm(total=n, desc=bar_desc, unit="ep", disable=not progress, dynamic_ncols=True)
    # The compile is its own phase: shown once per rollout function (splits of the same size
    # share it), and not counted in the progress bar's rate.
    compiled = getattr(fn, "compiled", False)
    lo = 0
    while lo < n:
        hi, path = saved.get(lo, (0, None))
        if path is not None and hi <= n:
            with np.load(path) as z:
                chunks.append({k: z[k] for k in z.files})
        else:
            # a batch stops where a saved one starts, so every episode is rolled once
            hi = min([lo + batch, n, *(s for s in saved if s > lo)])
            t0 = time.perf_counter()
            if not compiled:
                log(f"{bar_desc}: compiling the rollout ({batch} worlds) ...")
            out = fn(_pad(_take(layouts, lo, hi), batch), _pad(keys[lo:hi], batch))
            out = {k: np.asarray(v)[: hi - lo] for k, v in out.items()}
            if not compiled:
                log(f"{bar_desc}: compiled and ran the first batch in {time.perf_counter() - t0:.1f} s")
                bar.reset(total=n)
                bar.update(lo)
            _atomic_save(parts / f"{name}_{lo:06d}-{hi:06d}.npz", out)
            chunks.append(out)
            compiled = fn.compiled = True
        bar.update(hi - lo)
        lo = hi
    bar.close()
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def _policy_fn(pol, env, cfg: EvalConfig, steps: int):
    from jaxact import rollout

    def fn(layouts, keys):
        ep = rollout.run(pol, env, layouts, None, steps=steps, keys=keys,
                         latency_steps=cfg.latency_steps, contacts=cfg.contacts)
        return {k: getattr(ep, k) for k in FIELDS}

    return fn


def _expert_fn(env):
    """The scripted expert on the same layouts (sims.collect's rollout): the ceiling."""
    from sims import collect

    bot = collect.expert_for(env)
    # The expert's whole budget (it is sized for the slowest operator style, within the timeout)
    # whatever --steps the policy gets; the same length as sims.collect's rollouts, so a process
    # that just collected data reuses that compiled rollout.
    n_steps = min(bot.max_steps + collect.TAIL_STEPS, env.episode_length)

    def fn(layouts, keys):
        traj = collect.run_episodes(env, bot, keys, layouts, n_steps)
        score = np.asarray(traj.final_stage)
        return {"score": score, "success": score >= 4, "diverged": np.asarray(traj.diverged)}

    return fn


def _layout_features(lay) -> np.ndarray:
    """Where the fallen bottle lies as seen from the carriage's start (metres; yaw as a 10 cm
    unit vector): what an open-loop replay in the episode-wise frame must match."""
    pos = np.asarray(lay["bottle_pos"], np.float64)
    rail = np.asarray(lay["rail_start"], np.float64)
    yaw = np.asarray(lay["bottle_yaw"], np.float64)
    return np.stack([pos[:, 0] - rail[:, 0], pos[:, 1], pos[:, 2] - rail[:, 1],
                     0.1 * np.cos(yaw), 0.1 * np.sin(yaw)], axis=1)


def nearest_demonstrations(demo_layouts: dict, layouts) -> np.ndarray:
    """Index into `demo_layouts` (arrays of Layout fields, one row per demonstration) of the
    nearest demonstration to each layout: the bottle's pose relative to the start, the same
    bottle type wherever a demonstration has it (a mismatch costs 1 m)."""
    lay = {f: np.asarray(getattr(layouts, f)) for f in layouts._fields}
    a, b = _layout_features(lay), _layout_features(demo_layouts)
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    d += (lay["bottle_type"][:, None] != np.asarray(demo_layouts["bottle_type"])[None, :]) * 1.0
    return np.argmin(d, axis=1)


def _open_loop_fn(env, cfg: EvalConfig, steps: int, demos: dict | None = None):
    """Reference rows scored like a policy: with `demos` ({"layouts", "plans", "state0"} of
    the training demonstrations) the nearest one replayed open-loop; without, the floor."""
    from jaxact import rollout

    def fn(layouts, keys):
        plan = state0 = None
        if demos is not None:
            idx = nearest_demonstrations(demos["layouts"], layouts)
            plan, state0 = demos["plans"][idx], demos["state0"][idx]
        ep = rollout.open_loop(env, layouts, keys, plan, state0, steps=steps,
                               contacts=cfg.contacts)
        return {k: getattr(ep, k) for k in FIELDS}

    return fn


def _training_demonstrations(meta: dict, log, what: str):
    """(dataset, episode ids): the whole demonstrations among a checkpoint's training episodes
    (`meta`: its metadata), which must record their simulator layouts."""
    import jaxact.datasets as jd
    from sims import collect

    path = meta["config"]["dataset"]
    if not Path(path).exists():
        raise ValueError(f"{what}: the checkpoint's dataset {path} does not exist (its training "
                         "demonstrations are the layouts)")
    ds = jd.open_dataset(path)
    want = {"layout_" + f for f in collect.LAYOUT_FIELDS}
    if not want <= set(ds.sim_episode_keys):
        raise ValueError(f"{what}: {path} records no simulator layouts (sim_episode keys "
                         f"{sorted(ds.sim_episode_keys)}, expected {sorted(want)})")
    ids = np.asarray(meta["data"].get("episodes", range(ds.num_episodes)), np.int64)
    # A branch that continues another episode (an "origin" of its own) is a few steps from a
    # visited state, not a demonstration from the start.
    branches = {int(i) for i in ids if "origin" in ds.meta["episodes"][int(i)]}
    ids = np.asarray([i for i in ids if int(i) not in branches], np.int64)
    if branches:
        log(f"{what}: {len(branches)} branch episodes (they start mid-episode) left out")
    if ids.size == 0:
        raise ValueError(f"{what}: {path} has no whole demonstrations among the training "
                         f"episodes")
    return ds, ids


def load_demonstrations(pol, log) -> dict:
    """The training demonstrations of `pol`'s checkpoint (its dataset, its training episodes):
    layouts, action plans padded with their last target, first states."""
    from sims import collect

    ds, ids = _training_demonstrations(pol.meta, log, "--replay")
    eps = [ds.episode(int(i)) for i in ids]
    t_max = max(len(e["action"]) for e in eps)
    plans = np.stack([np.concatenate([e["action"], np.repeat(e["action"][-1:],
                                                             t_max - len(e["action"]), 0)])
                      for e in eps]).astype(np.float32)
    lay = {f: np.stack([np.asarray(e["sim_episode"]["layout_" + f]) for e in eps])
           for f in collect.LAYOUT_FIELDS}
    log(f"--replay: {len(eps)} training demonstrations of {ds.root} (up to {t_max} steps)")
    return {"layouts": lay, "plans": plans,
            "state0": np.stack([e["state"][0] for e in eps]).astype(np.float32)}


def training_layouts(pol, n: int, log):
    """(batched Layout, reset keys) of the first `n` whole training demonstrations of `pol`'s
    checkpoint: each world starts as its demonstration did (same layout; for sims.collect's
    episodes the same reset key, hence the same arm pose)."""
    import jax
    import jax.numpy as jnp

    from sims import collect

    ds, ids = _training_demonstrations(pol.meta, log, "--split train")
    ids = ids[:n]
    layouts = collect.layout_from_arrays(
        {"layout_" + f: ds.sim_episode["layout_" + f].take(ids) for f in collect.LAYOUT_FIELDS})
    keys, unknown = [], 0
    for i in ids:
        m = ds.episode_meta(int(i))
        # sims.collect's episodes: episode `episode_key` of `seed` (jaxact.feedback draws its
        # demonstrations' keys another way and marks them "feedback").
        if "seed" in m and "episode_key" in m and "feedback" not in m:
            keys.append(collect.reset_key(int(m["seed"]), int(m["episode_key"])))
        else:  # recorded elsewhere: the layout is known, the start pose's noise is not
            unknown += 1
            keys.append(jax.random.fold_in(jax.random.PRNGKey(0), int(i)))
    log(f"--split train: {len(ids)} training demonstrations of {ds.root}"
        + (f" ({unknown} without a recorded reset key: fresh start noise)" if unknown else ""))
    return layouts, jnp.stack(keys)


# Public names for the top layer's other users (jaxact.feedback scores its probe layouts with
# them: resumable atomic parts, the rollout's per-episode fields).
run_batches = _run_batches
policy_fn = _policy_fn
expert_fn = _expert_fn


# ------------------------------------------------------------------------------ summaries

def summarize(res: dict[str, np.ndarray], control_dt: float, seed: int = 0,
              joint_names: Sequence[str] | None = None,
              arm_joints: Sequence[int] | None = None) -> dict[str, Any]:
    """Table I/II figures of one policy on one set of episodes (one episode per layout).

    With `joint_names` (the robot spec's order of `res["clamps"]`' columns) and `arm_joints`
    (the indices of the rails and the arm) the clamps are also counted per joint and for the
    rails and arm alone: a gripper reopening after it lost the bottle is clamped by the
    envelope's rate limit at every reopening, which is no dangerous movement, and in a failing
    policy's episodes it outnumbers every other joint's clamps."""
    if (joint_names is None) != (arm_joints is None):
        raise ValueError("summarize: pass joint_names and arm_joints together")
    score = res["score"].astype(np.float64)
    n = len(score)
    out = {
        "episodes": n,
        "score": intervals.cluster_bootstrap(score, seed=seed).to_dict(),
        "score_sd": float(score.std(ddof=1)) if n > 1 else 0.0,
        "success": intervals.cluster_bootstrap(res["success"].astype(float), seed=seed).to_dict(),
        "histogram": [int(np.sum(res["score"] == s)) for s in range(5)],
    }
    if "stage_step" in res:
        ss = res["stage_step"]
        out["time_to_stage_s"] = [
            None if not np.any(ss[:, k] >= 0) else float(np.median(ss[ss[:, k] >= 0, k]) * control_dt)
            for k in range(4)]
        failed = ~res["success"]
        out["failures"] = {
            "episodes": int(failed.sum()),
            "stopped_at_stage": {str(s): int(np.sum(failed & (res["score"] == s))) for s in range(4)},
            "diverged": int(np.sum(failed & res["diverged"])),
            "with_clamps": int(np.sum(failed & (res["clamp_steps"] > 0))),
            "with_link_contacts": int(np.sum(failed & (res["contact_steps"] > 0))),
        }
        out["clamp_episodes"] = intervals.cluster_bootstrap((res["clamp_steps"] > 0).astype(float),
                                                            seed=seed).to_dict()
        if joint_names is not None and "clamps" in res:
            clamped = np.asarray(res["clamps"]) > 0  # (episodes, joints)
            if clamped.shape[1] != len(joint_names):
                raise ValueError(f"summarize: clamps have {clamped.shape[1]} joints, the spec "
                                 f"names {len(joint_names)}")
            arm = clamped[:, list(arm_joints)].any(axis=1)
            out["clamp_episodes_by_joint"] = {n: int(clamped[:, i].sum())
                                              for i, n in enumerate(joint_names)}
            out["arm_clamp_episodes"] = intervals.cluster_bootstrap(arm.astype(float),
                                                                    seed=seed).to_dict()
            out["failures"]["with_arm_clamps"] = int(np.sum(failed & arm))
        out["link_contact_episodes"] = intervals.cluster_bootstrap(
            (res["contact_steps"] > 0).astype(float), seed=seed).to_dict()
        out["upper_board_episodes"] = int(np.sum(res["upper_board_steps"] > 0))
        out["upright_at_end"] = int(np.sum(res["upright_at_end"]))
    return out


def _est(d: dict) -> intervals.Estimate:
    return intervals.Estimate(**d)


def format_tables(rows: dict[str, dict[str, dict]], splits: Sequence[str]) -> str:
    """Table I (score mean +- SD, 95% CI) and Table II (success, 95% CI), one column per row
    (policy), lines ID / OOD / Total, as in the paper."""
    names = list(rows)
    width = max(34, *(len(n) + 2 for n in names))
    lines = ["Table I - average score (0-4), mean +- SD [95% CI] (n episodes)"]
    lines.append(" " * 12 + "".join(f"{n:>{width}}" for n in names))
    for split in (*splits, "total"):
        cells = []
        for n in names:
            s = rows[n].get(split)
            if s is None:
                cells.append(f"{'-':>{width}}")
                continue
            e = _est(s["score"])
            cells.append(f"{e.value:.2f} +- {s['score_sd']:.2f} [{e.lo:.2f}, {e.hi:.2f}] (n={e.n})"
                         .rjust(width))
        lines.append(f"{split.upper() if split != 'total' else 'Total':<12}" + "".join(cells))
    lines.append("")
    lines.append("Table II - success rate (score 4) [95% CI] (n episodes)")
    lines.append(" " * 12 + "".join(f"{n:>{width}}" for n in names))
    for split in (*splits, "total"):
        cells = [f"{'-':>{width}}" if rows[n].get(split) is None else
                 _est(rows[n][split]["success"]).fmt(pct=True).rjust(width) for n in names]
        lines.append(f"{split.upper() if split != 'total' else 'Total':<12}" + "".join(cells))
    return "\n".join(lines)


def format_details(name: str, summary: dict[str, dict], splits) -> str:
    lines = [f"{name}:"]
    for split in (*splits, "total"):
        s = summary.get(split)
        if s is None or "failures" not in s:
            continue
        f = s["failures"]
        t = ", ".join("-" if v is None else f"{v:.1f}s" for v in s["time_to_stage_s"])
        arm_failed = (f" ({f['with_arm_clamps']} of the rails or arm)"
                      if "with_arm_clamps" in f else "")
        arm_all = (f" (rails or arm {_est(s['arm_clamp_episodes']).fmt(pct=True)})"
                   if "arm_clamp_episodes" in s else "")
        lines.append(
            f"  {split:<5} scores 0-4: {s['histogram']}; median time to stages 1-4: {t}; "
            f"failed {f['episodes']} (stopped at stage 0/1/2/3: "
            f"{[f['stopped_at_stage'][str(k)] for k in range(4)]}, diverged {f['diverged']}, "
            f"with clamps {f['with_clamps']}{arm_failed}, with arm-shelf contacts "
            f"{f['with_link_contacts']}); episodes with clamps "
            f"{_est(s['clamp_episodes']).fmt(pct=True)}{arm_all}, with arm-shelf "
            f"contacts {_est(s['link_contact_episodes']).fmt(pct=True)}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ manifest

def _git_commit() -> str:
    try:
        root = Path(__file__).resolve().parents[1]
        return subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def manifest(cfg: EvalConfig, policies, keys_by_split) -> dict[str, Any]:
    import importlib.metadata as md

    import jax

    versions = {}
    for pkg in ("jax", "jaxlib", "flax", "mujoco", "mujoco-mjx", "numpy", "orbax-checkpoint"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {
        "schema_version": EVAL_SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "commit": _git_commit(),
        "versions": versions,
        "python": platform.python_version(),
        "device": str(jax.devices()[0]), "backend": jax.default_backend(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "policies": [{
            "run": p.source, "step": p.step_number,
            "checkpoint_hash": p.meta.get("state_checksum"),
            "encoding": p.encoding, "exec": p.mode.name, "ensemble_m": p.mode.m,
            "envelope": p.envelope.to_dict()} for p in policies],
        "reset_keys": {s: np.asarray(k).tolist() for s, k in keys_by_split.items()},
    }


# ------------------------------------------------------------------------------ figures


def heatmap(path: Path, rail: np.ndarray, score: np.ndarray, title: str) -> None:
    """Mean score over the carriage's start X x Z (binned), with the episode count per cell."""
    plt = pyplot()
    xb = np.linspace(rail[:, 0].min() - 1e-6, rail[:, 0].max() + 1e-6, 13)
    zb = np.linspace(rail[:, 1].min() - 1e-6, rail[:, 1].max() + 1e-6, 7)
    total = np.histogram2d(rail[:, 0], rail[:, 1], [xb, zb], weights=score)[0]
    count = np.histogram2d(rail[:, 0], rail[:, 1], [xb, zb])[0]
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    fig, ax = plt.subplots(figsize=(8, 4))
    im = ax.pcolormesh(xb, zb, mean.T, vmin=0, vmax=4, cmap="viridis")
    for i in range(len(xb) - 1):
        for j in range(len(zb) - 1):
            if count[i, j]:
                ax.text((xb[i] + xb[i + 1]) / 2, (zb[j] + zb[j + 1]) / 2, f"{int(count[i, j])}",
                        ha="center", va="center", fontsize=6, color="w")
    ax.set_xlabel("carriage start X (m)")
    ax.set_ylabel("carriage start Z (m)")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, label="mean score (0-4); numbers: episodes")
    save_figure(fig, path, dpi=120)


def sweep_plot(path: Path, dxdz: np.ndarray, success: np.ndarray, title: str) -> dict:
    plt = pyplot()
    cells = {}
    for key in sorted({(round(float(a), 4), round(float(b), 4)) for a, b in dxdz}):
        m = (np.round(dxdz[:, 0], 4) == key[0]) & (np.round(dxdz[:, 1], 4) == key[1])
        cells[key] = intervals.cluster_bootstrap(success[m].astype(float))
    dxs = sorted({k[0] for k in cells})
    dzs = sorted({k[1] for k in cells})
    fig, ax = plt.subplots(figsize=(7, 4))
    for dz in dzs:
        xs = [dx for dx in dxs if (dx, dz) in cells]
        e = [cells[(dx, dz)] for dx in xs]
        ax.errorbar(np.asarray(xs) * 100, [v.value for v in e],
                    yerr=[[v.value - v.lo for v in e], [v.hi - v.value for v in e]],
                    marker="o", capsize=3, label=f"dz = {dz * 100:.0f} cm")
    ax.set_xlabel("carriage start offset dx from the training distribution (cm)")
    ax.set_ylabel("success rate (95% CI)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=7)
    save_figure(fig, path, dpi=120)
    return {f"{k[0]:+.3f},{k[1]:+.3f}": v.to_dict() for k, v in cells.items()}


def compare_plot(path: Path, rows: dict[str, dict], splits) -> None:
    """Fig. 5 of the paper: mean score per policy, ID / OOD / total, with 95% intervals."""
    plt = pyplot()
    groups = [*splits, "total"]
    names = list(rows)
    fig, ax = plt.subplots(figsize=(7, 4))
    w = 0.8 / max(len(names), 1)
    for i, n in enumerate(names):
        e = [_est(rows[n][g]["score"]) for g in groups]
        x = np.arange(len(groups)) + i * w
        ax.bar(x, [v.value for v in e], w, label=n,
               yerr=[[v.value - v.lo for v in e], [v.hi - v.value for v in e]], capsize=3)
    ax.set_xticks(np.arange(len(groups)) + w * (len(names) - 1) / 2, [g.upper() for g in groups])
    ax.set_ylabel("average score (0-4), 95% CI")
    ax.set_ylim(0, 4.2)
    ax.legend(fontsize=7)
    save_figure(fig, path, dpi=120)


def write_videos(directory: Path, pol, env, cfg, layouts, keys, res, steps: int, log) -> list[str]:
    """mp4s of the best and worst episodes: their batch is rolled again with the same layouts
    and keys, recording qpos, and the cameras are re-rendered from it: the sim's overview
    camera (>= 256 px) beside the policy's cameras stacked at --video-size."""
    import imageio.v2 as imageio
    import jax

    from jaxact import rollout

    order = np.lexsort((res["steps"], -res["score"]))  # best first: high score, then fast
    picks = {"best": order[: cfg.videos], "worst": order[::-1][: cfg.videos]}
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    v = cfg.video_size
    side = max(256, len(pol.cameras) * v)  # the overview: at least 256 px, as tall as the column
    render = jax.jit(jax.vmap(lambda q, lay: env.render_qpos(q, lay, v, pol.cameras),
                              in_axes=(0, None)))
    overview = jax.jit(jax.vmap(lambda q, lay: env.render_overview(q, lay, side), in_axes=(0, None)))
    for tag, idx in picks.items():
        for rank, i in enumerate(idx):
            i = int(i)
            one = _take(layouts, i, i + 1)
            ep = rollout.run(pol, env, one, None, steps=steps, keys=keys[i:i + 1], record=(0,),
                             latency_steps=cfg.latency_steps, contacts=False)
            replay_score = int(ep.score[0])
            n = int(ep.steps[0])
            qpos = np.asarray(ep.trajectories[0, :n:2])  # every 2nd step: 25 fps
            frames = []
            lay0 = jax.tree_util.tree_map(lambda x: x[0], one)
            for s in range(0, len(qpos), 32):
                imgs = np.asarray(render(qpos[s:s + 32], lay0))  # (b, n_cam, v, v, 3)
                over = np.asarray(overview(qpos[s:s + 32], lay0))  # (b, side, side, 3)
                column = np.concatenate(list(np.moveaxis(imgs, 1, 0)), axis=1)  # (b, n*v, v, 3)
                column = np.pad(column, ((0, 0), (0, side - column.shape[1]), (0, 0), (0, 0)))
                frames.extend(np.concatenate([over, column], axis=2))  # overview | cameras
            path = directory / f"{tag}{rank}_episode{i}_score{int(res['score'][i])}.mp4"
            with atomic_target(path) as tmp:
                imageio.mimwrite(tmp, frames, fps=25, macro_block_size=1)
            if replay_score != int(res["score"][i]):
                log(f"note: the replay of episode {i} scored {replay_score}, the evaluation "
                    f"{int(res['score'][i])} (a batch of one rounds differently)")
            written.append(str(path))
    return written


# ---------------------------------------------------------------------------------- main

def _load_policies(cfg: EvalConfig):
    from jaxact import policy as policy_lib

    step = None if cfg.step < 0 else cfg.step
    main = policy_lib.load(cfg.checkpoint, step=step, exec=cfg.exec)
    others = [policy_lib.load(r, exec=cfg.exec) for r in cfg.compare]
    return [main, *others]


def _label(pol, i: int) -> str:
    return f"{Path(pol.source).name} ({pol.encoding}, step {pol.step_number})" if pol.source else f"policy{i}"


def _episode_sets(cfg: EvalConfig, policies, log):
    """(env, control steps, {split: layouts}, {split: reset keys}) of `cfg`'s evaluation; with
    --split train, the first policy's training demonstrations come first."""
    import sims

    env = sims.make("bottle_recovery", image_size=None)
    steps = cfg.steps or env.episode_length
    sets = layout_sets(env, cfg)
    keys = layout_reset_keys(sets, cfg.seed)
    if cfg.split == "train":
        train = training_layouts(policies[0], cfg.episodes, log)
        sets, keys = {"train": train[0], **sets}, {"train": train[1], **keys}
    return env, steps, sets, keys


def precompile(cfg: EvalConfig, policies, log=print) -> dict[str, Any]:
    """--compile-only: the programs `evaluate` would run for each policy's rollouts (one per
    world count: splits of the same size share it), compiled and not run. The scripted expert
    and the references are not compiled. Returns {"compiled": [{policy, worlds, seconds}]}."""
    from jaxact import rollout

    env, steps, sets, _ = _episode_sets(cfg, policies, log)
    done = []
    for pi, pol in enumerate(policies):
        for n in sorted({_worlds_per_call(cfg.batch, _count(lay)) for lay in sets.values()}):
            lay = next(v for v in sets.values() if _count(v) >= n)
            t0 = time.perf_counter()
            log(f"{_label(pol, pi)}: compiling the rollout ({n} worlds), not running it ...")
            rollout.precompile(pol, env, _take(lay, 0, n), steps, cfg.latency_steps, cfg.contacts)
            done.append({"policy": _label(pol, pi), "worlds": n,
                         "seconds": round(time.perf_counter() - t0, 1)})
            log(f"{_label(pol, pi)}: compiled the rollout ({n} worlds) in {done[-1]['seconds']} s")
    return {"compiled": done}


def evaluate(cfg: EvalConfig, log=print) -> dict[str, Any]:
    """Run the evaluation of `cfg`; returns the eval.json content (also written to disk)."""
    policies = _load_policies(cfg)
    shapes = {p.core.input_image_shape for p in policies}
    if len(shapes) > 1:
        raise ValueError(f"--compare: the policies need different camera image sizes {shapes}")
    if cfg.compile_only:
        return precompile(cfg, policies, log)
    source = Path(policies[0].source)
    out = Path(cfg.out) if cfg.out else (source.with_name(source.stem + "_eval") if source.is_file()
                                         else source / "eval")
    parts = out / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    saved = out / "config.json"
    resolved = json.dumps(cfg.to_dict(), indent=2, sort_keys=True)
    if saved.exists() and rollout_key(json.loads(saved.read_text())) != rollout_key(cfg.to_dict()):
        # Results in parts/ belong to another configuration: start afresh.
        for f in parts.glob("*.npz"):
            f.unlink()
    atomic_write_text(saved, resolved)

    env, steps, sets, keys = _episode_sets(cfg, policies, log)
    labels = [_label(p, i) for i, p in enumerate(policies)]
    if len(set(labels)) < len(labels):  # e.g. two runs' train/ directories at the same step
        labels = [f"{lab} [{i}]" for i, lab in enumerate(labels)]
    results: dict[str, dict[str, dict]] = {}
    for pi, (pol, label) in enumerate(zip(policies, labels)):
        fn = _policy_fn(pol, env, cfg, steps)
        results[label] = {s: _run_batches(f"p{pi}_{s}", fn, sets[s], keys[s], cfg.batch, parts,
                                          f"{label} {s}", cfg.progress, log) for s in sets}
    if cfg.expert:
        fn = _expert_fn(env)
        results["scripted expert"] = {
            s: _run_batches(f"expert_{s}", fn, sets[s], keys[s], cfg.batch, parts,
                            f"expert {s}", cfg.progress, log) for s in sets if s != "sweep"}

    references = []
    if cfg.hold:
        references.append(("hold start pose (floor)", "hold", _open_loop_fn(env, cfg, steps)))
    if cfg.replay:
        demos = load_demonstrations(policies[0], log)
        references.append(("nearest demo, open loop (eps frame)", "replay",
                           _open_loop_fn(env, cfg, steps, demos)))
    for name, tag, fn in references:
        results[name] = {s: _run_batches(f"{tag}_{s}", fn, sets[s], keys[s], cfg.batch, parts,
                                         f"{tag} {s}", cfg.progress, log)
                         for s in sets if s != "sweep"}

    from sims.facts import JOINTS

    splits = [s for s in sets if s != "sweep"]
    dt = env.control_dt
    summaries = {}
    for name, by_split in results.items():
        summ = {s: summarize(by_split[s], dt, cfg.seed, env.joint_names, JOINTS.rails_and_arm)
                for s in splits}
        total = {k: np.concatenate([by_split[s][k] for s in splits]) for k in by_split[splits[0]]}
        summ["total"] = summarize(total, dt, cfg.seed, env.joint_names, JOINTS.rails_and_arm)
        summaries[name] = summ
    report = {"tables": format_tables(summaries, splits)}
    details = [format_details(n, summaries[n], splits) for n in labels]
    files = {}
    rail = {s: np.asarray(sets[s].rail_start) for s in sets}
    heat = out / "heatmap.png"
    heatmap(heat, np.concatenate([rail[s] for s in splits]),
            np.concatenate([results[labels[0]][s]["score"] for s in splits]),
            f"{labels[0]}: mean score over the start position ({cfg.grid} layouts, env {cfg.environment})")
    files["heatmap"] = str(heat)
    sweep = None
    if "sweep" in sets:
        _, dxdz = env.offset_sweep(cfg.sweep, environment=cfg.environment, seed=cfg.seed)
        dxdz = np.asarray(dxdz)
        sweep = {}
        for label in labels:
            path = out / (f"sweep_{labels.index(label)}.png" if len(labels) > 1 else "sweep.png")
            sweep[label] = sweep_plot(path, dxdz, results[label]["sweep"]["success"],
                                      f"{label}: success vs start offset")
            files[f"sweep:{label}"] = str(path)
    comparison = None
    if len(policies) > 1:
        comparison = {}
        first = results[labels[0]]
        for other in labels[1:]:
            comparison[other] = {}
            for s in (*splits,):
                a, b = first[s], results[other][s]
                comparison[other][s] = {
                    "score_difference": intervals.paired_difference(a["score"], b["score"]).to_dict(),
                    "success_mcnemar": intervals.mcnemar(a["success"], b["success"])}
        path = out / "compare.png"
        compare_plot(path, {n: summaries[n] for n in labels}, splits)
        files["compare"] = str(path)
    if cfg.videos:
        s0 = splits[-1]
        files["videos"] = write_videos(out / "videos", policies[0], env, cfg, sets[s0], keys[s0],
                                       results[labels[0]][s0], steps, log)
    doc = {
        "manifest": manifest(cfg, policies, keys),
        "config": cfg.to_dict(),
        "summaries": summaries,
        "comparison": comparison,
        "sweep": sweep,
        # the (dx, dz) start offset of each sweep episode, in the order of episodes[...]["sweep"]
        "sweep_dxdz": None if sweep is None else dxdz.tolist(),
        "files": files,
        "episodes": {name: {s: {k: v.tolist() for k, v in r.items()} for s, r in by.items()}
                     for name, by in results.items()},
        "layouts": {s: {f: np.asarray(getattr(l, f)).tolist() for f in l._fields}
                    for s, l in sets.items()},
        "tables": report["tables"],
    }
    atomic_write_text(out / "eval.json", json.dumps(doc, indent=1, sort_keys=True))
    log("")
    log(report["tables"])
    log("")
    for d in details:
        log(d)
    if comparison:
        for other, by in comparison.items():
            for s, c in by.items():
                d = _est(c["score_difference"])
                m = c["success_mcnemar"]
                log(f"  {labels[0]} - {other} [{s}]: score {d.fmt()}; success McNemar "
                    f"{m['a_only']} vs {m['b_only']} discordant, p = {m['p_value']:.3g}")
    log(f"\nwrote {out / 'eval.json'}, " + ", ".join(
        v if isinstance(v, str) else f"{len(v)} videos" for v in files.values()))
    return doc


def main(argv=None) -> int:
    try:
        cfg = parse_args(argv)
        check_before_writing(cfg)
        evaluate(cfg)
    except ValueError as e:
        print(f"jaxact.evaluate: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
