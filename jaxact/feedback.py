"""`python -m jaxact.feedback`: evaluation failures -> new demonstrations -> train on them.

    python -m jaxact.feedback --run runs/quickstart --rounds 1
    python -m jaxact.feedback --run runs/x --rounds 3 --episodes 64 --probe-episodes 1024 \\
        --steps-per-round 5000 --eval-episodes 500 --batch 1024 --eval-steps 0
    python -m jaxact.feedback --run runs/x --rounds 3 --strategy uniform   # the control arm
    python -m jaxact.feedback --run w.npz --out F --monitor-only   # round 0's monitor alone

Round r (1..K) starts from policy r-1 (round 0: the run's newest checkpoint when the feedback
run began) and runs, each step resumable:

1. **Probe.** Score policy r-1 on `probe_episodes` layouts of the *training* distribution
   (environments A and B, ID cabinets/levels/bottles by default, the data's start offsets, widened
   by `probe_dx`/`probe_dz` if asked), drawn with sims.collect's layout sampler from seed
   `PROBE_SEED + 1000 * seed + r`: layout i from fold_in(fold_in(PRNGKey(that seed), i), 0).
   The benchmark (`python -m jaxact.evaluate`) and the monitor below draw environment-B layouts
   from fold_in(PRNGKey(1000 * its seed + split), i): other keys, so the probe never scores (or
   trains on) the benchmark's layouts.
2. **Select.** The layouts that scored below 4, drawn with weight 4 - score (a layout again
   only once every other open failing one has been drawn), at most `cell_cap` of the round's
   new episodes in one (environment, cabinet, level, bottle type) cell (relaxed to
   ceil(M / failing cells) when fewer cells fail), so one failure mode cannot take every new
   episode. `--strategy uniform` (the control arm)
   draws the same number of probe layouts uniformly instead, without scoring the policy.
3. **Demonstrate.** The scripted expert on exactly those layouts (bottle, pose and the carriage's
   start rails), rolled as sims.collect rolls it; only score-4 episodes are kept (up to
   `expert_retries` more tries per layout with other keys); images rendered as the dataset stores
   them. Each episode's meta carries sims.collect's layout fields plus `feedback`: run, round,
   strategy, probe seed and index (the source layout), the policy's score there.
4. **Append.** One `jaxact.datasets.append_episodes`: a new dataset version, written atomically, so
   a round killed before it leaves the previous version; a rerun finds a round's episodes by
   their provenance and never appends them twice. Older versions stay readable.
5. **Train.** A new run OUT/round_RR/train on the grown dataset, initialised from policy r-1's
   weights (`--init-from`: a fresh AdamW state). Its split is the old one with the appended
   episodes on the training side, its statistics are recomputed. Where the starting weights'
   dataset is not this one byte for byte (the same recipe collected on another GPU), the split
   is made afresh over the episodes this run did not append (`--split-base`), so the new
   episodes still all train. Schedule of the continuation: a
   linear warm-up over `round_warmup` steps to `round_lr` (default: the run's warm-up and peak),
   then cosine to the run's lr_end over the rest of the round's `steps_per_round` steps.
6. **Monitor.** `jaxact.evaluate` of policy r on `eval_episodes` ID and OOD layouts of
   environment B with `--seed monitor_seed` (default 1; the benchmark's default is 0): score and
   success with 95% cluster-bootstrap intervals.

Writes into OUT (default RUN/feedback): config.json (the resolved config, atomic),
metrics.jsonl (one JSON line per round: ID/OOD/probe score and success with intervals, the added
episodes and their spread), tb/ (TensorBoard scalars, step = round), feedback.png, and per round
round_RR/{probe, demonstrations.json (how many were made, in how long, the draws the expert
failed), train, monitor, round.json}.

`--strategy dagger` replaces step 3: the policy is rolled again on the selected layouts (the
probe's reset keys, so it revisits the probe's episodes) and its whole simulator state kept at
`dagger_points` control steps spread over the episode; at each draw's visited state the
simulation is branched and the scripted expert takes over for one chunk (the policy's chunk H
steps; `sims.expert.Expert.resume`: its phase from the live state -- approach, close, lift and
turn from the live grasp, place, back off -- its plan from the live hand pose and where the
bottle is). The label of that state is the expert's next H actions, so each
branch is an episode of H frames that records its own origin: the s0 and F/T zero of the
policy's episode (`origin` in the dataset format), so the `eps` and F/T encodings of the label
are those of the state the policy was in. The expert declines only where the bottle stands
released with the hand away from it (nothing left to do); a draw whose layout has no usable
visited state (all declined, or the episode had ended) is dropped and counted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import jaxact  # noqa: F401  (XLA flags before jax)
from jaxact import intervals
from jaxact._files import atomic_write_text
from jaxact.config import TrainConfig, _f, _flag, add_dataclass_flags, with_defaults
from jaxact.plots import pyplot, save_figure

STRATEGIES = ("expert", "uniform", "dagger")
PROBE_SEED = 7_000_003  # + 1000 * seed + round: the probe's layout seeds
EXPERT_SEED = 9_000_011  # + 1000 * seed + round: the new demonstrations' episode keys
STAGES = 4
DAGGER_SEED = 9_500_017  # + 1000 * seed + round: the branches' expert keys


@dataclasses.dataclass(frozen=True)
class FeedbackConfig:
    run: str = _f("runs/quickstart", "the trained run to improve (python -m jaxact.train --out), "
                  "or a weights file of one (python -m jaxact.checkpoint weights: what a GPU job "
                  "brings back; pass --dataset where its recorded dataset is not on this machine)")
    rounds: int = _f(1, "feedback rounds: probe -> select -> demonstrate -> append -> train -> "
                     "monitor")
    episodes: int = _f(8, "new demonstrations per round (0 with --strategy uniform: the "
                       "control of a round's training alone, no probe run)")
    strategy: str = _f("expert", "expert: fresh expert episodes at the layouts where the policy "
                       "failed; uniform: at uniformly drawn probe layouts (the control arm); "
                       "dagger: the expert's next chunk of actions from states the policy "
                       "visited at those layouts (one branch per new episode)",
                       choices=STRATEGIES)
    dagger_points: int = _f(4, "dagger: control steps of each policy episode, spread evenly "
                            "over it, at which its state is kept to branch from")
    probe_episodes: int = _f(16, "probe layouts per round the policy is scored on to find its "
                             "failures (training distribution, environments A+B)")
    probe_split: str = _f("id", "probe layouts: in-distribution factors (the training "
                          "distribution) or the OOD ones (coverage)", choices=("id", "ood"))
    probe_dx: float = _f(0.0, "widen the probe's carriage start X by U(-dx, dx) (m) beyond the "
                         "data's offsets")
    probe_dz: float = _f(0.0, "widen the probe's carriage start Z by U(-dz, dz) (m)")
    cell_cap: float = _f(0.25, "at most this fraction of a round's new episodes in one "
                         "(environment, cabinet, level, bottle) cell (relaxed when fewer cells fail)")
    eval_episodes: int = _f(8, "monitor episodes per split (ID, OOD; environment B) each round")
    monitor_seed: int = _f(1, "jaxact.evaluate --seed of the monitor layouts (the benchmark's "
                           "default is 0)")
    steps_per_round: int = _f(0, "training steps per round (0: the run's --steps)")
    round_lr: float = _f(0.0, "peak learning rate of each round's schedule (0: the run's --lr)")
    round_warmup: int = _f(-1, "warm-up steps of each round's schedule (-1: the run's --warmup)")
    exec: str = _f("chunk:10", "execution of the probe and monitor episodes (ensemble | chunk:K)")
    eval_steps: int = _f(500, "control steps per probe/monitor episode (0: the env's 30 s timeout)")
    batch: int = _f(8, "worlds rolled at once (probe and monitor)")
    expert_batch: int = _f(8, "expert episodes rolled at once")
    expert_retries: int = _f(1, "more expert tries (other keys) at a layout where it failed")
    seed: int = _f(0, "seed of the probe layouts, the selection and the expert's episodes")
    train_seed: int = _f(-1, "seed of each round's training: data order and dropout (-1: the "
                         "run's --seed); another value repeats a round's training for its spread")
    dataset: str = _f("", "the dataset to grow (default: the run's); it must be one "
                      "python -m sims.collect made")
    out: str = _f("", "feedback directory (default: <run>/feedback)")
    progress: bool = _f(True, "progress bars")
    weights_out: bool = _f(False, "after each round's training, before its monitor, also write "
                           "its weights (bfloat16, no optimizer state) to OUT/round_RR/"
                           "weights.npz: what a GPU job cut afterwards can still bring back")
    monitor_only: bool = _f(False, "only round 0's monitor (no dataset needed), into OUT/round_00: "
                            "e.g. beside the dataset's collection on a GPU; the run then finds "
                            "its finished batches")

    def __post_init__(self):
        from jaxact.execution import ExecMode

        checks = [
            (self.rounds >= 0, "--rounds must be >= 0"),
            (self.episodes >= 0, "--episodes must be >= 0"),
            (self.probe_episodes >= 1, "--probe-episodes must be >= 1"),
            (self.eval_episodes >= 1, "--eval-episodes must be >= 1"),
            (self.steps_per_round >= 0, "--steps-per-round must be >= 0"),
            (self.round_lr >= 0 and self.round_warmup >= -1,
             "--round-lr must be >= 0 and --round-warmup >= -1"),
            (self.eval_steps >= 0, "--eval-steps must be >= 0"),
            (self.batch >= 1 and self.expert_batch >= 1, "--batch and --expert-batch must be >= 1"),
            (self.expert_retries >= 0, "--expert-retries must be >= 0"),
            (self.dagger_points >= 1, "--dagger-points must be >= 1"),
            (0 < self.cell_cap <= 1, "--cell-cap must be in (0, 1]"),
            (self.probe_dx >= 0 and self.probe_dz >= 0, "--probe-dx and --probe-dz must be >= 0"),
            (self.seed >= 0 and self.monitor_seed >= 0, "--seed and --monitor-seed must be >= 0"),
            (self.train_seed >= -1, "--train-seed must be >= -1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        ExecMode.parse(self.exec)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# Fields that may change when a feedback run is continued; the rest must match config.json.
CONTINUABLE = {"rounds", "progress", "monitor_only", "weights_out"}


def parse_args(argv: Sequence[str] | None = None) -> FeedbackConfig:
    from jaxact.config import OneLineParser

    p = OneLineParser(prog="python -m jaxact.feedback", description=__doc__.split("\n\n")[0])
    add_dataclass_flags(p, FeedbackConfig, FeedbackConfig(), "default")
    cfg = FeedbackConfig(**vars(p.parse_args(argv)))
    _check_before_writing(cfg)
    return cfg


def _check_before_writing(cfg: FeedbackConfig) -> None:
    """What run() would find wrong only after writing config.json (or building the simulator):
    a --out or --dataset that is not a directory, an --exec the run's chunk cannot hold. Reads
    the run's newest checkpoint metadata only (run() reports a missing run itself)."""
    from jaxact.execution import ExecMode

    if cfg.out and Path(cfg.out).exists() and not Path(cfg.out).is_dir():
        raise ValueError(f"--out {cfg.out}: exists and is not a directory")
    if cfg.dataset and not Path(cfg.dataset).is_dir():
        raise ValueError(f"--dataset {cfg.dataset}: no such dataset directory")
    run_dir = Path(cfg.run)
    if not (run_dir / "checkpoints").is_dir() and not run_dir.is_file():
        return
    try:
        chunk = read_meta(base_checkpoint(run_dir))["act_config"]["chunk"]
    except Exception:  # noqa: BLE001 — unreadable or no step: run() reports it
        return
    try:
        ExecMode.parse(cfg.exec, int(chunk))
    except ValueError as e:
        raise ValueError(f"--exec {cfg.exec} for {run_dir}: {e}") from None


# ------------------------------------------------------------------------------ selection

def select_targets(scores, cells, n: int, cell_cap: float = 0.25, seed: int = 0) -> np.ndarray:
    """Indices of the probe layouts that get the round's `n` new demonstrations.

    Only layouts that scored below 4 are drawn, one at a time, with probability proportional
    to 4 - score among the *open* layouts drawn least so far: a layout is open while its cell
    (any hashable id per layout in `cells`) holds fewer than max(ceil(cell_cap * n),
    ceil(n / failing cells)) of the draws, and it is drawn again only once every open failing
    layout has been (each draw gets its own expert episode). Empty when nothing failed.
    Deterministic given `seed`.
    """
    scores = np.asarray(scores)
    cells = np.asarray(cells)
    if scores.shape != cells.shape or scores.ndim != 1:
        raise ValueError(f"select_targets: scores {scores.shape} and cells {cells.shape} must be "
                         f"equal-length vectors (one per probe layout)")
    fail = np.flatnonzero(scores < STAGES)
    if n <= 0 or fail.size == 0:
        return np.zeros(0, np.int64)
    fail_cells = cells[fail]
    cap = max(math.ceil(cell_cap * n), math.ceil(n / len(np.unique(fail_cells))))
    weight = (STAGES - scores[fail]).astype(np.float64)
    drawn = np.zeros(fail.size)
    per_cell: dict[Any, int] = {}
    rng = np.random.default_rng([int(seed), 0xFEED])
    chosen = []
    for _ in range(n):
        open_ = np.array([per_cell.get(c, 0) < cap for c in fail_cells])  # cap x cells >= n
        least = open_ & (drawn == drawn[open_].min())
        w = weight * least
        j = int(rng.choice(fail.size, p=w / w.sum()))
        chosen.append(int(fail[j]))
        drawn[j] += 1
        per_cell[fail_cells[j]] = per_cell.get(fail_cells[j], 0) + 1
    return np.asarray(chosen, np.int64)


def uniform_targets(count: int, n: int, seed: int = 0) -> np.ndarray:
    """The control arm: n probe layouts drawn uniformly (without replacement while possible)."""
    if n <= 0:
        return np.zeros(0, np.int64)
    rng = np.random.default_rng([int(seed), 0x0F0F])
    reps = -(-n // count)
    return np.concatenate([rng.permutation(count) for _ in range(reps)])[:n].astype(np.int64)


def cell_names(layouts) -> np.ndarray:
    """'ENV/cabC/lvlL/BOTTLE' of every layout of a batched Layout (the selection's cells)."""
    from sims import world

    f = {k: np.asarray(getattr(layouts, k)) for k in ("environment", "cabinet", "level",
                                                       "bottle_type")}
    return np.array([f"{world.ENVIRONMENTS[e].name}/cab{c}/lvl{lv}/{world.BOTTLE_TYPES[b].name}"
                     for e, c, lv, b in zip(f["environment"], f["cabinet"], f["level"],
                                            f["bottle_type"])])


def spread(cells: Sequence[str]) -> dict[str, Any]:
    """How the added episodes spread over cells and factors."""
    cells = list(cells)
    counts: dict[str, int] = {}
    for c in cells:
        counts[c] = counts.get(c, 0) + 1
    by: dict[str, dict[str, int]] = {k: {} for k in ("environment", "cabinet", "level", "bottle")}
    for c in cells:
        for k, v in zip(by, c.split("/")):
            by[k][v] = by[k].get(v, 0) + 1
    return {"cells": dict(sorted(counts.items())), "n_cells": len(counts),
            "max_cell_share": max(counts.values()) / len(cells) if cells else 0.0,
            "by_factor": {k: dict(sorted(v.items())) for k, v in by.items()}}


# ------------------------------------------------------------------------------ probe

def probe_seed(cfg: FeedbackConfig, round_: int) -> int:
    return PROBE_SEED + 1000 * cfg.seed + round_


def probe_layouts(cfg: FeedbackConfig, round_: int):
    """The round's probe layouts (a batched sims Layout): sims.collect's sampler over
    environments A and B from `probe_seed`, start offsets widened by probe_dx/probe_dz."""
    import jax.numpy as jnp

    from sims import collect

    seed = probe_seed(cfg, round_)
    lay = collect.sample_layouts(seed, 0, cfg.probe_episodes, ("A", "B"), cfg.probe_split)
    if cfg.probe_dx or cfg.probe_dz:
        rng = np.random.default_rng([seed, 0xD0])
        u = rng.uniform(-1.0, 1.0, (cfg.probe_episodes, 2)) * [cfg.probe_dx, cfg.probe_dz]
        lay = lay._replace(rail_start=lay.rail_start + jnp.asarray(u, jnp.float32))
    return lay


def _reset_keys(seed: int, n: int):
    import jax

    from jaxact import rollout

    return rollout.reset_keys(jax.random.fold_in(jax.random.PRNGKey(seed), 1), n)


def score_probe(policy_dir: str, env, layouts, seed: int, cfg: FeedbackConfig, parts: Path,
                log) -> dict[str, np.ndarray]:
    """The policy's per-episode results on the probe layouts (resumable parts in `parts`)."""
    from jaxact import evaluate, policy as policy_lib

    pol = policy_lib.load(policy_dir, exec=cfg.exec)
    steps = cfg.eval_steps or env.episode_length
    ecfg = evaluate.EvalConfig(checkpoint=policy_dir, exec=cfg.exec, steps=steps, batch=cfg.batch)
    fn = evaluate.policy_fn(pol, env, ecfg, steps)
    parts.mkdir(parents=True, exist_ok=True)
    n = int(np.asarray(layouts.cabinet).shape[0])
    return evaluate.run_batches("probe", fn, layouts, _reset_keys(seed, n), cfg.batch, parts,
                                "probe", cfg.progress, log)


# ------------------------------------------------------------------------------ demonstrations

def _check_sim_dataset(ds) -> None:
    from sims import collect

    extra = ds.meta.get("extra", {})
    if ds.meta.get("source") != collect.SOURCE or extra.get("renderer") != collect.RENDERER_NAME:
        raise ValueError(
            f"{ds.root}: feedback adds simulator demonstrations, so the dataset must be one "
            f"python -m sims.collect made (source {ds.meta.get('source')!r}, renderer "
            f"{extra.get('renderer')!r}; expected {collect.SOURCE!r}, {collect.RENDERER_NAME!r})")
    want = {"layout_" + f for f in collect.LAYOUT_FIELDS}
    if set(ds.sim_episode_keys) != want or set(ds.sim_keys) != {"qpos"}:
        raise ValueError(f"{ds.root}: sim arrays {sorted(ds.sim_keys)} / per-episode "
                         f"{sorted(ds.sim_episode_keys)}, expected ['qpos'] / {sorted(want)}")


def _take(tree, idx):
    import jax

    return jax.tree_util.tree_map(lambda x: x[np.asarray(idx)], tree)


def _render_frames(render, qpos: np.ndarray, layout_arrays: dict, chunk: int = 64) -> np.ndarray:
    """(T, n_cam, H, W, 3) frames of one episode, `chunk` frames per call (sims.collect's shape,
    so the compiled renderer is shared)."""
    out = []
    for s in range(0, len(qpos), chunk):
        q = qpos[s:s + chunk]
        n = len(q)
        if n < chunk:
            q = np.concatenate([q, np.repeat(q[-1:], chunk - n, 0)])
        batch = {"qpos": q, **{k: np.repeat(v[None], chunk, 0) for k, v in layout_arrays.items()}}
        out.append(np.asarray(render(batch))[:n])
    return np.concatenate(out)


def _layout_arrays(lay_np, b: int) -> dict[str, np.ndarray]:
    """World b's layout as a dataset's sim_episode arrays (sims.collect's fields)."""
    from sims import collect

    return {"layout_" + f: np.asarray(getattr(lay_np, f)[b]) for f in collect.LAYOUT_FIELDS}


def _layout_meta(arrays: dict, key: int, seed: int, split: str) -> dict[str, Any]:
    """The per-episode meta sims.collect writes, for a new episode at that layout."""
    from sims import world

    e = int(arrays["layout_environment"])
    return {
        "episode_key": int(key), "seed": int(seed), "split": split,
        "environment": world.ENVIRONMENTS[e].name,
        "cabinet": int(arrays["layout_cabinet"]), "level": int(arrays["layout_level"]),
        "bottle_type": world.BOTTLE_TYPES[int(arrays["layout_bottle_type"])].name,
        "bottle_pos": [round(float(v), 6) for v in arrays["layout_bottle_pos"]],
        "bottle_yaw": round(float(arrays["layout_bottle_yaw"]), 6),
        "rail_start": [round(float(v), 6) for v in arrays["layout_rail_start"]],
    }


def expert_demos(env, layouts, targets: np.ndarray, key_seed: int, batch: int, retries: int,
                 image_shape, cameras, provenance: list[dict], split: str,
                 progress: bool = True) -> tuple[list[dict], list[int]]:
    """Expert episodes at layouts[targets[j]] for every j: (episodes as write_dataset dicts in
    target order, the targets the expert failed at on every try). Target j's try a uses
    fold_in(fold_in(PRNGKey(key_seed), j), a) as sims.collect's episode key; only episodes that
    the rubric scored 4 by the expert's final hold are kept, cut as sims.collect cuts them."""
    import jax
    from tqdm import tqdm

    from sims import collect

    bot = collect.expert_for(env)
    steps = bot.max_steps + collect.TAIL_STEPS
    render = None
    if image_shape is not None:
        render = jax.jit(collect.render_fn(tuple(image_shape), cameras))
    base = jax.random.PRNGKey(int(key_seed))
    kept: dict[int, dict] = {}
    failed: list[int] = []
    pending = [(j, 0) for j in range(len(targets))]
    bar = tqdm(total=len(targets), desc="expert demonstrations", unit="ep", disable=not progress,
               dynamic_ncols=True)
    while pending:
        todo, pending = pending[:batch], pending[batch:]
        idx = [int(targets[j]) for j, _ in todo]
        idx += [idx[-1]] * (batch - len(idx))  # pad to the compiled batch
        keys = [jax.random.fold_in(jax.random.fold_in(base, j), a) for j, a in todo]
        keys = jax.numpy.stack(keys + [keys[-1]] * (batch - len(keys)))
        lay = _take(layouts, idx)
        traj = jax.device_get(collect.run_episodes(env, bot, keys, lay, steps))
        lay_np = jax.device_get(lay)
        for b, (j, a) in enumerate(todo):
            done = np.asarray(traj.done[b])
            finished = bool(done.any())
            length = min(int(np.argmax(done)) + 1 + collect.TAIL_STEPS if finished else steps, steps)
            stage = int(traj.stage[b][length - 1])
            if not (finished and stage == STAGES and not bool(traj.diverged[b])):
                if a < retries:
                    pending.append((j, a + 1))
                else:
                    failed.append(j)
                    bar.update(1)
                continue
            arrays = _layout_arrays(lay_np, b)
            phase = np.asarray(traj.phase[b][:length])
            meta = {
                **_layout_meta(arrays, j, key_seed, split),
                "score": stage, "success": True, "length": length,
                "regrasps": int(np.sum(np.diff(phase) < 0)),
                "feedback": {**provenance[j], "attempt": int(a)},
            }
            ep = {"state": np.asarray(traj.state[b][:length], np.float32),
                  "ft": np.asarray(traj.ft[b][:length], np.float32),
                  "action": np.asarray(traj.action[b][:length], np.float32),
                  "sim": {"qpos": np.asarray(traj.qpos[b][:length], np.float32)},
                  "sim_episode": arrays, "meta": meta}
            if render is not None:
                frames = _render_frames(render, ep["sim"]["qpos"], arrays)
                ep["images"] = {c: np.ascontiguousarray(frames[:, i]) for i, c in enumerate(cameras)}
            kept[j] = ep
            bar.update(1)
    bar.close()
    return [kept[j] for j in sorted(kept)], sorted(failed)


def branch_points(steps: int, points: int) -> tuple[int, ...]:
    """`points` control steps spread evenly over an episode of `steps` (never 0 or the end)."""
    return tuple(sorted({max(1, min(steps - 1, round(steps * (j + 1) / (points + 1))))
                         for j in range(points)}))


def assign_branches(targets: np.ndarray, usable: dict[int, np.ndarray],
                    seed: int = 0) -> list[int | None]:
    """For each draw j of layout targets[j], the index of the visited state it branches from:
    a layout's draws take its usable points in a seeded random order (cycling when drawn more
    often than it has points), so single draws spread over the whole episode rather than all
    taking its first point; None where it has none. `usable[layout]` is a bool vector over
    the branch points."""
    rng = np.random.default_rng([int(seed), 0xDA66])
    order = {t: rng.permutation(np.flatnonzero(usable[t])) for t in sorted(usable)}
    seen: dict[int, int] = {}
    out: list[int | None] = []
    for t in (int(x) for x in targets):
        ok = order[t]
        k = seen.get(t, 0)
        seen[t] = k + 1
        out.append(int(ok[k % ok.size]) if ok.size else None)
    return out


def dagger_branches(env, policy_dir: str, cfg: FeedbackConfig, layouts, probe_keys,
                    targets: np.ndarray, key_seed: int, image_shape, cameras,
                    provenance: list[dict], log) -> tuple[list[dict], list[int]]:
    """DAgger labels: (episodes as write_dataset dicts in draw order, the draws without a
    usable visited state). The policy revisits the probe episodes of the drawn layouts (same
    reset keys) with its state kept at `branch_points`; a usable state is one the episode had
    not ended before and the expert can take over from (`Expert.resume`); the expert then
    acts for the policy's chunk H from there (key fold_in(PRNGKey(key_seed), j) for draw j)."""
    import jax
    import jax.numpy as jnp

    from jaxact import policy as policy_lib, rollout
    from sims import collect

    pol = policy_lib.load(policy_dir, exec=cfg.exec)
    horizon = int(pol.core.chunk)
    steps = cfg.eval_steps or env.episode_length
    at = branch_points(steps, cfg.dagger_points)
    uniq = np.unique(targets)
    n = cfg.batch
    bot = collect.expert_for(env)
    reset = jax.jit(jax.vmap(env.reset))
    resume_ok = jax.jit(jax.vmap(jax.vmap(lambda s, s0: bot.resume(s, jax.random.PRNGKey(0), s0)[1],
                                          in_axes=(0, None)), in_axes=(1, 0)))
    snaps_b, starts_b, usable_b = [], [], []  # per batch of layouts, padding cut off
    for b in range(0, uniq.size, n):
        idx = uniq[b:b + n]
        pad = np.concatenate([idx, np.repeat(idx[-1:], n - idx.size)])
        lay, keys = _take(layouts, pad), probe_keys[pad]
        ep, snaps = rollout.run_with_snapshots(pol, env, lay, None, at, steps=steps, keys=keys)
        starts = reset(keys, lay)
        live = np.asarray(ep.steps)[:, None] > np.asarray(at)[None, :]
        usable_b.append((np.asarray(resume_ok(snaps, starts)) & live)[:idx.size])  # (layouts, P)
        snaps_b.append(jax.tree_util.tree_map(lambda x: x[:, :idx.size], snaps))
        starts_b.append(jax.tree_util.tree_map(lambda x: x[:idx.size], starts))
    # The visited states of every drawn layout: (P, U, ...), their episodes' starts (U, ...).
    snaps_all = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x, 1), *snaps_b)
    starts_all = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x, 0), *starts_b)
    usable = np.concatenate(usable_b)
    row = {int(t): i for i, t in enumerate(uniq)}
    which = assign_branches(targets, {int(t): usable[i] for i, t in enumerate(uniq)}, key_seed)
    failed = [j for j, w in enumerate(which) if w is None]
    draws = [j for j, w in enumerate(which) if w is not None]
    render = jax.jit(collect.render_fn(tuple(image_shape), cameras)) if image_shape else None
    base = jax.random.PRNGKey(int(key_seed))
    episodes: list[dict] = []
    for b in range(0, len(draws), cfg.expert_batch):
        chunk = draws[b:b + cfg.expert_batch]
        chunk_p = chunk + [chunk[-1]] * (cfg.expert_batch - len(chunk))
        u = np.asarray([row[int(targets[j])] for j in chunk_p])
        w = np.asarray([which[j] for j in chunk_p])
        states = jax.tree_util.tree_map(lambda x: x[w, u], snaps_all)
        starts = _take(starts_all, u)
        keys = jnp.stack([jax.random.fold_in(base, j) for j in chunk_p])
        traj, _ = collect.run_branches(env, bot, keys, states, starts, horizon)
        traj = jax.device_get(traj)
        s0 = np.asarray(jax.vmap(env.joint_state)(starts))
        ft0 = np.asarray(starts.data.sensordata[:, env.ft_ids])
        lay_np = jax.device_get(states.layout)
        for k, j in enumerate(chunk):
            arrays = _layout_arrays(lay_np, k)
            meta = {
                **_layout_meta(arrays, j, key_seed, cfg.probe_split),
                "length": horizon,
                "feedback": {**provenance[j], "branch_step": int(at[which[j]]),
                             "label": f"the expert's next {horizon} actions from a visited state"},
            }
            ep_d = {"state": np.asarray(traj.state[k], np.float32),
                    "ft": np.asarray(traj.ft[k], np.float32),
                    "action": np.asarray(traj.action[k], np.float32),
                    "sim": {"qpos": np.asarray(traj.qpos[k], np.float32)},
                    "sim_episode": arrays,
                    "origin": {"state": s0[k], "ft": ft0[k]}, "meta": meta}
            if render is not None:
                frames = _render_frames(render, ep_d["sim"]["qpos"], arrays)
                ep_d["images"] = {c: np.ascontiguousarray(frames[:, i]) for i, c in enumerate(cameras)}
            episodes.append(ep_d)
    log(f"dagger: {len(episodes)} branches of {horizon} steps from the states at control steps "
        f"{list(at)}")
    return episodes, failed


def provenance_records(run_id: str, round_: int, strategy: str, seed: int, targets, policy: str,
                       scores, cells) -> list[dict[str, Any]]:
    """The `feedback` meta of each new episode: where it came from and how the policy (a
    checkpoint directory or a weights file) scored there."""
    step = int(read_meta(policy)["step"])
    return [{"run": run_id, "round": round_, "strategy": strategy, "probe_seed": seed,
             "probe_index": int(i), "policy": policy, "policy_step": step,
             "policy_score": None if scores is None else int(scores[i]), "cell": str(cells[i])}
            for i in targets]


def round_episodes(ds, run_id: str, round_: int) -> list[int]:
    """Episodes of `ds` that feedback run `run_id` added in `round_` (by their provenance)."""
    return [i for i, e in enumerate(ds.meta["episodes"])
            if (fb := _provenance(e)).get("run") == run_id and fb.get("round") == round_]


def episodes_before_run(ds, run_id: str) -> int:
    """How many of `ds`'s episodes precede the first one feedback run `run_id` appended (all of
    them when it appended none): the data a split made afresh for its training covers."""
    for i, e in enumerate(ds.meta["episodes"]):
        if _provenance(e).get("run") == run_id:
            return i
    return ds.num_episodes


def _provenance(episode_record: dict) -> dict:
    """The `feedback` provenance in a dataset episode record's meta ({} for other episodes)."""
    return (episode_record.get("meta") or {}).get("feedback") or {}


# ------------------------------------------------------------------------------ bookkeeping

def _latest_step_dir(run_dir: Path) -> str:
    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()) \
        if (run_dir / "checkpoints").is_dir() else []
    if not steps:
        raise ValueError(f"--run {run_dir}: no checkpoints (train it first: python -m "
                         f"jaxact.train --out {run_dir})")
    return str(run_dir.absolute() / "checkpoints" / str(steps[-1]))


def base_checkpoint(run: Path) -> str:
    """Round 0's policy: the run's newest checkpoint, or the weights file given as --run."""
    from jaxact import checkpoint

    if checkpoint.is_weights_file(run):
        return str(run.absolute())
    return _latest_step_dir(run)


def default_out(run: str) -> Path:
    """RUN/feedback; beside a weights file, <stem>_feedback (as evaluate's <stem>_eval)."""
    run = Path(run)
    return (run.with_name(run.stem + "_feedback") if run.is_file() else run / "feedback").absolute()


def _existing_run(cfg: FeedbackConfig) -> Path:
    run_dir = Path(cfg.run)
    if not run_dir.exists():
        raise ValueError(f"--run {run_dir}: no such run directory or weights file")
    return run_dir


def _resolve(cfg: FeedbackConfig, out: Path) -> dict[str, Any]:
    """The config with every default filled from the run (what config.json records)."""
    run_dir = _existing_run(cfg)
    saved = out / "config.json"
    if saved.exists():  # a continued feedback run keeps what it resolved at its start
        old = json.loads(saved.read_text())
        given = {k: v for k, v in cfg.to_dict().items() if k not in CONTINUABLE}
        saved_given = with_defaults(FeedbackConfig, old["given"])
        diff = {k: (saved_given[k], v) for k, v in given.items() if saved_given[k] != v}
        if diff:
            raise ValueError(f"{saved}: this feedback run was made with another config ("
                             + ", ".join(f"{k}: saved {a!r}, given {b!r}" for k, (a, b) in diff.items())
                             + "); pass another --out, or the same flags")
        return {**old["resolved"], "rounds": cfg.rounds}
    base = base_checkpoint(run_dir)
    meta = read_meta(base)
    tcfg = meta["config"]
    dataset = cfg.dataset or meta["data"]["dataset"].get("abs_path") or tcfg["dataset"]
    if not Path(dataset).exists():
        raise ValueError(f"the run's dataset {dataset} does not exist (pass --dataset)")
    steps = cfg.steps_per_round or int(tcfg["steps"])
    warmup = int(tcfg["warmup"]) if cfg.round_warmup < 0 else cfg.round_warmup
    return {"run": str(run_dir.absolute()), "out": str(out.absolute()), "base_checkpoint": base,
            "dataset": str(Path(dataset).absolute()), "rounds": cfg.rounds,
            "steps_per_round": steps, "round_lr": cfg.round_lr or float(tcfg["lr"]),
            "round_warmup": warmup, "round_decay_steps": max(1, steps - warmup),
            "lr_end": float(tcfg["lr_end"])}


def _summary(est: dict) -> dict:
    return {k: est[k] for k in ("value", "lo", "hi", "n")}


# The monitor's evaluate settings that feedback's own fields set (evaluate's -> feedback's)
_MONITOR_FROM = {"episodes": "eval_episodes", "exec": "exec", "steps": "eval_steps",
                 "seed": "monitor_seed", "batch": "batch", "progress": "progress"}


def _monitor_config(policy_dir: str, out: Path, cfg: FeedbackConfig):
    from jaxact import evaluate

    return evaluate.EvalConfig(
        checkpoint=policy_dir, split="all", environment="B", out=str(out), expert=False,
        **{e: getattr(cfg, f) for e, f in _MONITOR_FROM.items()})


def _monitor_setting(key: str) -> str:
    """An evaluate setting by what a feedback user would change (its flag, or the policy)."""
    return "the policy" if key == "checkpoint" else (
        _flag(_MONITOR_FROM[key]) if key in _MONITOR_FROM else key)


def _monitor_key(config: dict) -> dict:
    from jaxact import evaluate

    key = evaluate.rollout_key(config)
    if key.get("checkpoint"):  # the same checkpoint by another path is the same policy
        key["checkpoint"] = os.path.realpath(key["checkpoint"])
    return key


def _saved_monitor_key(rec: dict, rdir: Path) -> dict | None:
    if "monitor_config" in rec:  # (None: pinned as unknown)
        return None if rec["monitor_config"] is None else _monitor_key(rec["monitor_config"])
    saved = rdir / "monitor" / "config.json"
    return _monitor_key(json.loads(saved.read_text())) if saved.exists() else None


def monitor_differs(rec: dict, rdir: Path, cfg: FeedbackConfig) -> list[str]:
    """The settings in which the monitor of round record `rec` (in rdir) differs from the one
    `cfg` asks of its policy ([]: its results stand), named by feedback's flags. A round 0
    can come from elsewhere (--monitor-only, or an earlier arm's record copied in) with other
    episodes, seed, execution or steps. The record's own copy of its monitor's settings
    decides (written with its results, so a rerun cut midway leaves the old ones); records
    older than that copy have only monitor/config.json."""
    got = _saved_monitor_key(rec, rdir)
    if got is None:
        return ["(no record of its settings)"]
    want = _monitor_key(_monitor_config(rec["policy"], rdir / "monitor", cfg).to_dict())
    return sorted(_monitor_setting(k) for k in got.keys() | want.keys()
                  if got.get(k) != want.get(k))


def _monitor(policy_dir: str, out: Path, cfg: FeedbackConfig, log) -> dict:
    """ID and OOD score/success of a policy on the monitor layouts (jaxact.evaluate)."""
    from jaxact import evaluate

    ecfg = _monitor_config(policy_dir, out, cfg)
    doc = evaluate.evaluate(ecfg, log=log)
    summ = next(iter(doc["summaries"].values()))
    return {"monitor_config": _monitor_key(ecfg.to_dict()),
            **{s: {"score": _summary(summ[s]["score"]), "score_sd": summ[s]["score_sd"],
                   "success": _summary(summ[s]["success"]), "histogram": summ[s]["histogram"]}
               for s in ("id", "ood", "total")}}


def _scalars(rec: dict) -> dict[str, float]:
    out = {}
    for split in ("id", "ood", "probe"):
        for k in ("score", "success"):
            e = (rec.get(split) or {}).get(k)
            if e:
                out.update({f"{split}/{k}": e["value"], f"{split}/{k}_lo": e["lo"],
                            f"{split}/{k}_hi": e["hi"]})
    add = rec.get("added")
    if add:
        out.update({"added/episodes": add["added"], "added/unique_layouts": add["unique_layouts"],
                    "added/cells": add["n_cells"], "added/max_cell_share": add["max_cell_share"],
                    "added/expert_failures": len(add["expert_failed"])})
    if "dataset_episodes" in rec:
        out["dataset/episodes"] = rec["dataset_episodes"]
    return out


def write_logs(out: Path, records: list[dict]) -> None:
    """metrics.jsonl, tb/ and feedback.png from every finished round (rewritten each time, so
    a rerun after a crash leaves them whole)."""
    atomic_write_text(out / "metrics.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n"
                                                for r in records))
    from tensorboardX import SummaryWriter

    tb = out / "tb"
    shutil.rmtree(tb, ignore_errors=True)
    w = SummaryWriter(str(tb))
    for r in records:
        for k, v in _scalars(r).items():
            w.add_scalar(f"feedback/{k}", v, r["round"])
    w.close()
    plot(out / "feedback.png", records)


def plot(path: Path, records: list[dict]) -> None:
    """Score and success (95% intervals) per round, ID and OOD, and the added episodes."""
    plt = pyplot()
    rounds = [r["round"] for r in records]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, ylabel, top in ((axes[0], "score", "mean score (0-4), 95% CI", 4.2),
                                 (axes[1], "success", "success rate, 95% CI", 1.02)):
        for split, marker in (("id", "o"), ("ood", "s")):
            e = [r[split][key] for r in records]
            ax.errorbar(rounds, [v["value"] for v in e],
                        yerr=[[v["value"] - v["lo"] for v in e], [v["hi"] - v["value"] for v in e]],
                        marker=marker, capsize=3, label=f"{split.upper()} (n={e[0]['n']})")
        ax.set_xlabel("round (0 = before feedback)")
        ax.set_ylabel(ylabel)
        ax.set_ylim(-0.02 * top, top)
        ax.set_xticks(rounds)
        ax.legend(fontsize=7)
    added = [(r["round"], r["added"]) for r in records if r.get("added")]
    ax = axes[2]
    if added:
        xs = [a for a, _ in added]
        ax.bar(xs, [b["added"] for _, b in added], color="tab:green")
        for x, (_, b) in zip(xs, added):
            ax.text(x, b["added"], f"{b['n_cells']} cells\nmax {b['max_cell_share']:.0%}",
                    ha="center", va="bottom", fontsize=7)
        ax.set_xticks(xs)
    ax.set_xlabel("round")
    ax.set_ylabel("demonstrations added")
    save_figure(fig, path, dpi=110)


# ------------------------------------------------------------------------------ the loop

@dataclasses.dataclass
class FeedbackResult:
    out: Path
    rounds_done: int
    records: list[dict]
    exit_code: int


def run(cfg: FeedbackConfig, log=print) -> FeedbackResult:
    """Run (or continue) the feedback rounds of `cfg`; see the module doc."""
    import jaxact.datasets as jd
    import sims

    out = Path(cfg.out).absolute() if cfg.out else default_out(cfg.run)
    if cfg.monitor_only:
        base = base_checkpoint(_existing_run(cfg))
        log(f"jaxact.feedback: round 0's monitor only: {base} on {cfg.eval_episodes} ID + "
            f"{cfg.eval_episodes} OOD episodes (env B, seed {cfg.monitor_seed}) -> "
            f"{out / 'round_00' / 'monitor'}")
        _monitor(base, out / "round_00" / "monitor", cfg, log)
        return FeedbackResult(out, 0, [], 0)
    res = _resolve(cfg, out)
    ds = jd.open_dataset(res["dataset"])
    _check_sim_dataset(ds)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", json.dumps({"given": {k: v for k, v in cfg.to_dict().items()
                                                           if k not in CONTINUABLE},
                                                 "resolved": res}, indent=2, sort_keys=True))
    env = sims.make("bottle_recovery", image_size=None)
    run_id = res["out"]
    records: list[dict] = []

    r0 = out / "round_00"
    rec0 = _load_record(r0, cfg, log, policy=res["base_checkpoint"])
    if rec0 is None:
        log(f"jaxact.feedback: round 0 = {res['base_checkpoint']}: monitoring it "
            f"({cfg.eval_episodes} ID + {cfg.eval_episodes} OOD episodes, env B, seed "
            f"{cfg.monitor_seed})")
        rec0 = {"round": 0, "policy": res["base_checkpoint"], "dataset_version": ds.version,
                "dataset_episodes": ds.num_episodes,
                **_monitor(res["base_checkpoint"], r0 / "monitor", cfg, log)}
        atomic_write_text(r0 / "round.json", json.dumps(rec0, indent=1, sort_keys=True))
    records.append(rec0)
    write_logs(out, records)
    prev = res["base_checkpoint"]
    for r in range(1, res["rounds"] + 1):
        rdir = out / f"round_{r:02d}"
        rec = _load_record(rdir, cfg, log)
        if rec is not None:
            records.append(rec)
            prev = rec["policy"]
            continue
        rec, code = _round(cfg, res, r, rdir, prev, env, run_id, log)
        if code:
            write_logs(out, records)
            return FeedbackResult(out, r - 1, records, code)
        records.append(rec)
        write_logs(out, records)
        prev = rec["policy"]
        log(_round_line(rec))
    done = len(records) - 1
    log(f"\njaxact.feedback: {done} round(s) in {out}\n"
        f"  metrics:     {out / 'metrics.jsonl'}\n  plot:        {out / 'feedback.png'}\n"
        f"  TensorBoard: tensorboard --logdir {out / 'tb'}\n  policy:      {prev}")
    return FeedbackResult(out, done, records, 0)


def _load_record(rdir: Path, cfg: FeedbackConfig, log, policy: str | None = None) -> dict | None:
    """A finished round's record; its monitor rerun first where it was made with other
    settings than `cfg`'s (the round's training and data stand). With `policy` (round 0: the
    run's starting weights), a record of another policy is not this run's: None."""
    f = rdir / "round.json"
    if not f.exists():
        return None
    rec = json.loads(f.read_text())
    if policy is not None and os.path.realpath(rec["policy"]) != os.path.realpath(policy):
        log(f"round {rec['round']}: {f} is of another policy ({rec['policy']}), not {policy}: "
            f"made again")
        return None
    differ = monitor_differs(rec, rdir, cfg)
    if differ:
        if not Path(rec["policy"]).exists():
            raise ValueError(f"{f}: its monitor was made with other settings ({', '.join(differ)}) "
                             f"and its policy {rec['policy']} is gone, so it cannot be "
                             f"monitored again; pass the flags it was made with, or another --out")
        log(f"round {rec['round']}: its monitor in {rdir / 'monitor'} was made with other "
            f"settings ({', '.join(differ)}): monitoring {rec['policy']} again")
        # The record keeps its old settings until the new results replace them (evaluate
        # writes monitor/config.json first): a rerun cut midway is rerun again, never taken
        # for the new settings' results.
        pinned = {**rec, "monitor_config": _saved_monitor_key(rec, rdir)}
        atomic_write_text(f, json.dumps(pinned, indent=1, sort_keys=True))
        rec = {**rec, **_monitor(rec["policy"], rdir / "monitor", cfg, log)}
        atomic_write_text(f, json.dumps(rec, indent=1, sort_keys=True))
    return rec


def _round_line(rec: dict) -> str:
    a, p = rec["added"], rec.get("probe")
    probe = (f"probe: {p['failures']}/{p['episodes']} layouts failed (score "
             f"{p['score']['value']:.2f}); " if p else "")
    return (f"round {rec['round']}: {probe}added {a['added']} demonstrations at "
            f"{a['unique_layouts']} layouts in {a['n_cells']} cells (largest cell "
            f"{a['max_cell_share']:.0%}); dataset version {rec['dataset_version']} "
            f"({rec['dataset_episodes']} episodes); ID success "
            f"{intervals.Estimate(**rec['id']['success'], clusters=0).fmt(pct=True)}, OOD "
            f"{intervals.Estimate(**rec['ood']['success'], clusters=0).fmt(pct=True)}")


def _round(cfg: FeedbackConfig, res: dict, r: int, rdir: Path, prev: str, env, run_id: str,
           log) -> tuple[dict, int]:
    import jaxact.datasets as jd
    from jaxact import evaluate, train

    rdir.mkdir(parents=True, exist_ok=True)
    layouts = probe_layouts(cfg, r)
    cells = cell_names(layouts)
    seed = probe_seed(cfg, r)
    probe = None
    scores = None
    if cfg.strategy in ("expert", "dagger"):
        log(f"round {r}: probing {prev} on {cfg.probe_episodes} layouts (environments A+B, "
            f"{cfg.probe_split}, seed {seed})")
        got = score_probe(prev, env, layouts, seed, cfg, rdir / "probe", log)
        scores = got["score"].astype(np.int64)
        summ = evaluate.summarize(got, env.control_dt, cfg.seed)
        probe = {"episodes": int(scores.size), "failures": int(np.sum(scores < STAGES)),
                 "score": _summary(summ["score"]), "success": _summary(summ["success"]),
                 "histogram": summ["histogram"], "seed": seed}
        targets = select_targets(scores, cells, cfg.episodes, cfg.cell_cap, seed)
    else:  # uniform: the control arm
        targets = uniform_targets(cfg.probe_episodes, cfg.episodes, seed)

    ds = jd.open_dataset(res["dataset"])
    version_before = ds.version
    already = round_episodes(ds, run_id, r)
    failed: list[int] = []
    # The draws the expert failed on every try leave no episode: written before the append,
    # so a round resumed after it still reports them.
    made_record = rdir / "demonstrations.json"
    if already:
        log(f"round {r}: its {len(already)} demonstrations are already in {ds.root} (version "
            f"{ds.version}); not collected or appended again")
        if made_record.exists():
            failed = json.loads(made_record.read_text())["failed"]
    elif targets.size:
        provenance = provenance_records(run_id, r, cfg.strategy, seed, targets, prev, scores,
                                        cells)
        image_shape = ds.image_shape if ds.stores_images else None
        made_t0 = time.perf_counter()
        if cfg.strategy == "dagger":
            log(f"round {r}: branching the expert from states {prev} visited at "
                f"{len(np.unique(targets))} probe layouts ({targets.size} branches)")
            episodes, failed = dagger_branches(
                env, prev, cfg, layouts, _reset_keys(seed, cfg.probe_episodes), targets,
                DAGGER_SEED + 1000 * cfg.seed + r, image_shape, ds.spec.cameras, provenance,
                log)
            if failed:
                log(f"round {r}: {len(failed)} draws had no visited state to branch from (the "
                    f"episode had ended, or the bottle stood released; dropped)")
        else:
            log(f"round {r}: collecting {targets.size} expert demonstrations at "
                f"{len(np.unique(targets))} probe layouts")
            episodes, failed = expert_demos(
                env, layouts, targets, EXPERT_SEED + 1000 * cfg.seed + r, cfg.expert_batch,
                cfg.expert_retries, image_shape, ds.spec.cameras, provenance, cfg.probe_split,
                cfg.progress)
            if failed:
                log(f"round {r}: the expert failed at {len(failed)} of them on every try "
                    f"(dropped)")
        # (a phase of device time: the log is where a cut call shows where its time went)
        made_s = time.perf_counter() - made_t0
        log(f"round {r}: {len(episodes)} demonstrations made in {made_s:.1f} s (compilation "
            f"included)")
        atomic_write_text(made_record, json.dumps({"made": len(episodes), "seconds": made_s,
                                                   "failed": [int(j) for j in failed]}))
        if episodes:
            log(f"round {r}: appending {len(episodes)} episodes to {ds.root} (version "
                f"{ds.version})")
            t0 = time.perf_counter()
            ds = jd.append_episodes(res["dataset"], episodes)
            log(f"round {r}: {ds.root} is at version {ds.version} ({ds.num_episodes} episodes) "
                f"in {time.perf_counter() - t0:.1f} s")
    elif cfg.episodes == 0:
        log(f"round {r}: --episodes 0: no demonstrations added (the control of the round's "
            f"training alone, on the data as it is)")
    else:
        log(f"round {r}: no probe layout failed: no demonstrations added (the round still "
            f"trains, so every arm gets the same compute)")
    added_ids = round_episodes(ds, run_id, r)
    added_cells = [ds.episode_meta(i)["feedback"]["cell"] for i in added_ids]
    added = {"requested": int(targets.size), "added": len(added_ids),
             "unique_layouts": len({ds.episode_meta(i)["feedback"]["probe_index"]
                                    for i in added_ids}),
             "expert_failed": [int(targets[j]) for j in failed], "episode_ids": added_ids,
             **spread(added_cells)}

    train_dir = rdir / "train"
    has_ckpt = (train_dir / "checkpoints").is_dir() and any(
        p.name.isdigit() for p in (train_dir / "checkpoints").iterdir())
    prev_meta = read_meta(prev)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    base = TrainConfig.from_dict({k: v for k, v in prev_meta["config"].items() if k in names})
    steps = res["steps_per_round"]
    tcfg = dataclasses.replace(
        base, out=str(train_dir), dataset=res["dataset"], steps=steps,
        warmup=res["round_warmup"], decay_steps=res["round_decay_steps"], lr=res["round_lr"],
        lr_end=res["lr_end"], init_from=prev, resume=has_ckpt, feedback_rounds=0,
        seed=base.seed if cfg.train_seed < 0 else cfg.train_seed,
        ckpt_every=min(base.ckpt_every, steps), progress=cfg.progress,
        split_base=episodes_before_run(ds, run_id))
    log(f"round {r}: training {steps} steps from {prev}'s weights on version {ds.version} "
        f"(warm-up {tcfg.warmup} steps to lr {tcfg.lr:g}, cosine to {tcfg.lr_end:g} over "
        f"{tcfg.decay_steps})" + (" - resuming" if has_ckpt else ""))
    result = train.run(tcfg, log=log)
    if result.status != "done":
        log(f"round {r}: training stopped ({result.status}); rerun to continue")
        return {}, result.exit_code or 1
    policy = str(train_dir.absolute() / "checkpoints" / str(result.end_step))
    weights = rdir / "weights.npz"
    if cfg.weights_out and not weights.exists():
        from jaxact import checkpoint

        got = checkpoint.save_weights(train_dir, weights, result.end_step)
        log(f"round {r}: wrote {weights} (step {got['step']}, {got['bytes'] / 1e6:.1f} MB)")
    log(f"round {r}: monitoring {policy}")
    rec = {"round": r, "strategy": cfg.strategy, "policy": policy, "init_from": prev,
           "dataset_version_before": version_before, "dataset_version": ds.version,
           "dataset_episodes": ds.num_episodes, "probe": probe, "added": added,
           "schedule": {"steps": steps, "warmup": tcfg.warmup, "lr": tcfg.lr,
                        "lr_end": tcfg.lr_end, "decay_steps": tcfg.decay_steps,
                        "seed": tcfg.seed},
           **_monitor(policy, rdir / "monitor", cfg, log)}
    atomic_write_text(rdir / "round.json", json.dumps(rec, indent=1, sort_keys=True))
    return rec, 0


def read_meta(step_dir: str) -> dict:
    """The metadata of RUN/checkpoints/STEP or of a weights file (without their arrays)."""
    from jaxact import checkpoint

    p = Path(step_dir)
    if checkpoint.is_weights_file(p):
        meta = checkpoint.read_weights_meta(p)
        if meta is None:
            raise ValueError(f"--run {p}: not a weights file of python -m jaxact.checkpoint "
                             f"weights (no readable metadata in it)")
        return meta
    ck = checkpoint.Checkpointer(p.parent.parent)
    try:
        return ck.read_meta(int(p.name))
    finally:
        ck.close()


def main(argv=None) -> int:
    try:
        cfg = parse_args(argv)
        result = run(cfg)
    except SystemExit as e:  # argparse: --help, or a mistake it already printed in one line
        return int(e.code or 0)
    except ValueError as e:
        print(f"jaxact.feedback: {e}", file=sys.stderr)
        return 2
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
