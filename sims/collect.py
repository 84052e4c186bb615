"""Expert demonstrations -> a native jaxact dataset (`python -m sims.collect`).

```bash
python -m sims.collect --episodes 64 --out data/smoke                       # CPU smoke test
python -m sims.collect --episodes 2500 --environments A,B --seed 0 --out data/sim_paper \
    --image-size 0        # paper scale: store the sim state, render on device while training
python -m sims.collect --recipe quickstart --out data/quickstart
```

```python
from sims import collect
path = collect.ensure_dataset(recipe="quickstart", out="data/quickstart")  # generate if missing
traj = collect.run_episodes(env, bot, keys, layouts, steps)   # jitted, vmapped expert rollouts
render = collect.render_fn(image_size=(48, 48))   # BatchPipeline(render_fn=...) for sim datasets
```

Episodes are rolled in vmapped batches, each a `lax.scan` over control steps inside one jit:
reset -> expert.step -> env.step, recording the observed state, raw F/T, the action and the
qpos (everything needed to re-render the cameras). An episode ends when the expert finishes its
final hold; it is kept only if the rubric scored 4 by then (the failure rate goes into the
dataset's `extra` metadata). Images are rendered afterwards from the stored qpos of the kept
frames only, or not at all (`image_size=0`: the dataset stores `sim/qpos` and the layout per
episode, and `render_fn` redraws the frames on device).

Deterministic given the seed: layouts, expert styles and every per-step draw are derived from
it, batches are processed in a fixed order, and the dataset's timestamps are derived from the
seed (not the clock), so the same seed and arguments give byte-identical files on one
machine. Across GPUs they need not: MJX's float results differ with the card and its autotuning,
so a few expert episodes end a step apart or fail (the 2500-episode recipe gave 1,354,374 /
1,354,202 / 1,354,381 frames on two H200s and an H100; benchmarks/RESULTS.md, 2026-12-24).
"""

from __future__ import annotations

import datetime
import sys
from pathlib import Path
from typing import Any, NamedTuple, Sequence

from jaxact import _xla
from jaxact._cli import OneLineParser

_xla.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxact.spec import GHOST  # noqa: E402
from sims import expert as expert_lib  # noqa: E402
from sims import layouts as layouts_lib  # noqa: E402
from sims import world  # noqa: E402
import sims  # noqa: E402

SOURCE = "sims.collect"
LAYOUT_FIELDS = ("environment", "cabinet", "level", "bottle_type", "bottle_pos", "bottle_yaw",
                 "rail_start")
RENDERER_NAME = "bottle_recovery"  # the jaxact.renderers entry point of render_fn (pyproject)
TAIL_STEPS = 10  # control steps recorded after the expert's last hold (the robot at rest)


class Trajectory(NamedTuple):
    """Per-step records of a batch of expert episodes, each (B, T, ...)."""

    state: jax.Array  # (B, T, 10) joint positions observed before the action
    ft: jax.Array  # (B, T, 6) raw wrist F/T
    action: jax.Array  # (B, T, 10) absolute joint targets
    qpos: jax.Array  # (B, T, nq) full simulator configuration (re-rendering)
    phase: jax.Array  # (B, T) expert phase index
    stage: jax.Array  # (B, T) rubric stage after the step
    done: jax.Array  # (B, T) the expert had finished by this step
    diverged: jax.Array  # (B,) physics went non-finite
    final_stage: jax.Array  # (B,) rubric stage at the end of the rollout


def episode_keys(key: jax.Array):
    """reset, expert-init and per-step keys of one episode."""
    k_reset, k_init, k_steps = jax.random.split(key, 3)
    return k_reset, k_init, k_steps


def _episode(env, bot, key, layout, steps: int):
    k_reset, k_init, k_steps = episode_keys(key)
    s = env.reset(k_reset, layout)
    es = bot.init(s, k_init)
    return _expert_scan(env, bot, s, es, k_steps, steps)


def _expert_scan(env, bot, s, es, k_steps, steps: int, final_state: bool = False,
                 hold=None):
    """The expert acting for `steps` control steps from (env state s, expert state es); with
    `hold` = (flag, targets), a flagged world holds those joint targets instead."""

    def body(carry, t):
        s, es = carry
        obs_state = env.joint_state(s)
        ft = s.data.sensordata[env.ft_ids]
        action, es = bot.step(es, s, jax.random.fold_in(k_steps, t))
        if hold is not None:
            action = jnp.where(hold[0], hold[1], action)
        s2 = env.step(s, action)
        rec = (obs_state, ft, action, s.data.qpos, es.phase, s2.score.stage, bot.done(es))
        return (s2, es), rec

    (s, es), rec = jax.lax.scan(body, (s, es), jnp.arange(steps))
    if final_state:
        return rec, s.diverged, env.episode_score(s), s
    return rec, s.diverged, env.episode_score(s)


_ROLLOUTS: dict = {}
_EXPERTS: dict = {}


def expert_for(env) -> expert_lib.Expert:
    """One Expert per env, so every caller shares the compiled rollouts."""
    if id(env) not in _EXPERTS:
        _EXPERTS[id(env)] = expert_lib.Expert(env.facts, env.world_model)
    return _EXPERTS[id(env)]


def run_episodes(env, bot, keys: jax.Array, layout, steps: int) -> Trajectory:
    """Roll `len(keys)` expert episodes (one per layout) for `steps` control steps, vmapped in
    one jitted scan (compiled once per env, expert and shapes; on the CPU at most
    `sims.CPU_MAX_WORLDS` worlds a call, see `sims.in_world_slices`)."""
    fn = _ROLLOUTS.get((id(env), id(bot), steps))
    if fn is None:
        fn = jax.jit(jax.vmap(lambda k, lay: _episode(env, bot, k, lay, steps)))
        _ROLLOUTS[(id(env), id(bot), steps)] = fn
    rec, diverged, final = sims.in_world_slices(fn, int(keys.shape[0]), keys, layout)
    state, ft, action, qpos, phase, stage, done = rec
    return Trajectory(state, ft, action, qpos, phase, stage, done, diverged, final)


def _branch(env, bot, key, state, start, steps: int):
    k_init, k_steps = jax.random.split(key)
    es, able = bot.resume(state, k_init, start)
    rec, diverged, final, end = _expert_scan(env, bot, state, es, k_steps, steps, True,
                                             hold=(~able, env.joint_state(state)))
    return rec, diverged, final, able, end


def run_branches(env, bot, keys: jax.Array, states, start_states, steps: int,
                 final_state: bool = False):
    """The expert taking over at each of `states` (env States, batched; `start_states` the
    states their episodes began at) for `steps` control steps (`Expert.resume`): (Trajectory,
    able (B,) bool -- False where it declined, and that world held its joints still instead;
    those rows are not labels), and the env States it left if `final_state`."""
    fn = _ROLLOUTS.get(("branch", id(env), id(bot), steps))
    if fn is None:
        fn = jax.jit(jax.vmap(lambda k, s, s0: _branch(env, bot, k, s, s0, steps)))
        _ROLLOUTS[("branch", id(env), id(bot), steps)] = fn
    rec, diverged, final, able, end = sims.in_world_slices(fn, int(keys.shape[0]), keys, states,
                                                           start_states)
    state, ft, action, qpos, phase, stage, done = rec
    traj = Trajectory(state, ft, action, qpos, phase, stage, done, diverged, final)
    return (traj, able, end) if final_state else (traj, able)


# ---- rendering from stored qpos ------------------------------------------------------------


def layout_from_arrays(arrays: dict) -> layouts_lib.Layout:
    """A (batched) Layout from the dataset's per-episode `layout_*` arrays."""
    return layouts_lib.Layout(*(jnp.asarray(arrays["layout_" + f]) for f in LAYOUT_FIELDS))


def render_fn(image_size: int | tuple[int, int], cameras: Sequence[str] = GHOST.cameras):
    """`render(sim_batch) -> (B, n_cam, H, W, 3) uint8` from a batch of stored `qpos` and
    `layout_*` arrays: the frame the cameras saw, rebuilt by MJX kinematics and `sims.render`.
    Pure JAX (usable inside jit, e.g. as `BatchPipeline(render_fn=...)`)."""
    size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    env = sims.make("bottle_recovery", image_size=None)
    cameras = tuple(cameras)
    env.render_args(size, cameras)  # bad sizes or camera names fail here, not when traced

    def one(qpos, layout):  # the one implementation, shared with env.observe_as_trained
        return env.render_qpos(qpos, layout, size, cameras)

    def fn(sim_batch: dict) -> jax.Array:
        return jax.vmap(one)(jnp.asarray(sim_batch["qpos"]), layout_from_arrays(sim_batch))

    return fn


def _render_episode(render, qpos: np.ndarray, layout_arrays: dict, chunk: int) -> np.ndarray:
    """(T, n_cam, H, W, 3) frames of one episode, rendered `chunk` frames per call."""
    t = len(qpos)
    out = []
    for s in range(0, t, chunk):
        q = qpos[s:s + chunk]
        n = len(q)
        if n < chunk:  # pad to the compiled shape
            q = np.concatenate([q, np.repeat(q[-1:], chunk - n, 0)])
        batch = {"qpos": q, **{k: np.repeat(v[None], chunk, 0) for k, v in layout_arrays.items()}}
        out.append(np.asarray(render(batch))[:n])
    return np.concatenate(out)


# ---- collection ----------------------------------------------------------------------------


# Episode i of a seed draws everything from fold_in(fold_in(PRNGKey(seed), i), stream): its
# layout from one stream, its rollout (reset, expert style, per-step draws) from the other.
LAYOUT_STREAM = 0
ROLLOUT_STREAM = 1


def _episode_key(seed: int, i, stream: int = ROLLOUT_STREAM) -> jax.Array:
    """Episode i's key of `stream` (i may be traced: vmap over episode indices)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), i), stream)


def sample_layouts(seed: int, first: int, count: int, environments: Sequence[str],
                   split: str = "id") -> layouts_lib.Layout:
    """Layouts of episodes first..first+count-1: episode i draws from its LAYOUT_STREAM key in
    environment environments[i % len]."""
    envs = [world.ENV_INDEX[e] for e in environments]
    idx = np.arange(first, first + count)
    parts, order = [], []
    for j, e in enumerate(envs):  # one vmapped draw per environment, then back in episode order
        mine = idx[idx % len(envs) == j]
        if len(mine):
            keys = jax.vmap(lambda i: _episode_key(seed, i, LAYOUT_STREAM))(jnp.asarray(mine))
            parts.append(jax.vmap(lambda k, e=e: layouts_lib.sample(k, split, e))(keys))
            order.append(mine)
    lay = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *parts)
    perm = np.argsort(np.concatenate(order), kind="stable")
    return jax.tree_util.tree_map(lambda x: x[perm], lay)


def episode_keys_for(seed: int, first: int, count: int) -> jax.Array:
    """(count, 2) keys of episodes first..first+count-1 (the per-episode rollout keys)."""
    idx = jnp.arange(first, first + count)
    return jax.vmap(lambda i: _episode_key(seed, i, ROLLOUT_STREAM))(idx)


def reset_key(seed: int, i: int) -> jax.Array:
    """The key `env.reset` got in episode (attempt) i of a collection with `seed`: what replays
    that demonstration's start pose."""
    return episode_keys(episode_keys_for(seed, i, 1)[0])[0]


def _check_environments(environments) -> list[str]:
    envs = [e.strip() for e in (environments.split(",") if isinstance(environments, str)
                                else environments) if e.strip()]
    bad = [e for e in envs if e not in world.ENV_INDEX]
    if not envs or bad:
        raise ValueError(f"environments must be a non-empty subset of {sorted(world.ENV_INDEX)}, "
                         f"got {environments!r}")
    return envs


def collect_episodes(episodes: int, environments: Sequence[str] = ("A", "B"), seed: int = 0,
                     batch: int = 8, image_size: int | tuple[int, int] = 0,
                     cameras: Sequence[str] = GHOST.cameras, split: str = "id",
                     max_attempts: int | None = None, progress: bool = True,
                     render_chunk: int = 64) -> tuple[list[dict], dict]:
    """Roll expert episodes in batches until `episodes` successful ones (score 4) are kept.

    Returns (episodes as write_dataset dicts, summary with attempts / failures / stages).
    `image_size` 0 stores no images (only `sim/qpos` + `sim_episode/layout_*`).
    """
    from tqdm import tqdm

    if episodes < 1 or batch < 1:
        raise ValueError(f"episodes and batch must be >= 1, got {episodes}, {batch}")
    envs = _check_environments(environments)
    max_attempts = max_attempts or max(2 * episodes, episodes + 2 * batch)
    per_call = sims.max_worlds(batch)
    if per_call < batch:  # the same episodes: layouts and keys are drawn per attempt
        print(f"sims.collect: rolling {per_call} episodes at a time, not {batch} "
              f"(CPU: sims.CPU_MAX_WORLDS)", file=sys.stderr)
        batch = per_call
    env = sims.make("bottle_recovery", image_size=None)
    bot = expert_for(env)
    steps = bot.max_steps + TAIL_STEPS
    render = render_fn(image_size, cameras) if image_size else None
    if render is not None:
        render = jax.jit(render)
    kept: list[dict] = []
    attempts, stage_counts = 0, np.zeros(5, np.int64)
    failures: list[dict] = []
    bar = tqdm(total=episodes, desc="expert episodes", unit="ep", disable=not progress,
               dynamic_ncols=True)
    while len(kept) < episodes and attempts < max_attempts:
        lay = sample_layouts(seed, attempts, batch, envs, split)
        keys = episode_keys_for(seed, attempts, batch)
        traj = jax.device_get(run_episodes(env, bot, keys, lay, steps))
        lay_np = jax.device_get(lay)
        examined = 0  # the episodes of this batch looked at: the rest of a last batch is unused
        for j in range(batch):
            idx = attempts + j
            if idx >= max_attempts or len(kept) >= episodes:
                break
            examined += 1
            done = np.asarray(traj.done[j])
            finished = bool(done.any())
            length = int(np.argmax(done)) + 1 + TAIL_STEPS if finished else steps
            length = min(length, steps)
            stage = int(traj.stage[j][length - 1])
            ok = finished and stage == 4 and not bool(traj.diverged[j])
            stage_counts[stage if not bool(traj.diverged[j]) else 0] += 1
            layout_arrays = {"layout_" + f: np.asarray(getattr(lay_np, f)[j]) for f in LAYOUT_FIELDS}
            meta = _episode_meta(idx, seed, split, layout_arrays, traj, j, length, stage)
            if not ok:
                failures.append(meta)
                continue
            ep = {
                "state": np.asarray(traj.state[j][:length], np.float32),
                "ft": np.asarray(traj.ft[j][:length], np.float32),
                "action": np.asarray(traj.action[j][:length], np.float32),
                "sim": {"qpos": np.asarray(traj.qpos[j][:length], np.float32)},
                "sim_episode": layout_arrays,
                "meta": meta,
            }
            if render is not None:
                frames = _render_episode(render, ep["sim"]["qpos"], layout_arrays, render_chunk)
                ep["images"] = {c: np.ascontiguousarray(frames[:, i]) for i, c in enumerate(cameras)}
            kept.append(ep)
            bar.update(1)
        attempts += examined
        bar.set_postfix(attempts=attempts, failed=attempts - len(kept))
    bar.close()
    summary = {
        "attempts": attempts,
        "kept": len(kept),
        "failed": attempts - len(kept),
        "failure_rate": (attempts - len(kept)) / max(attempts, 1),
        "final_stage_counts": {str(s): int(c) for s, c in enumerate(stage_counts)},
        "failures": [{k: f[k] for k in ("episode_key", "environment", "cabinet", "level",
                                        "bottle_type", "score", "length")} for f in failures],
    }
    return kept, summary


def _episode_meta(idx, seed, split, layout_arrays, traj, j, length, stage) -> dict:
    e = int(layout_arrays["layout_environment"])
    bt = int(layout_arrays["layout_bottle_type"])
    phase = np.asarray(traj.phase[j][:length])
    return {
        "episode_key": int(idx),
        "seed": int(seed),
        "split": split,
        "environment": world.ENVIRONMENTS[e].name,
        "cabinet": int(layout_arrays["layout_cabinet"]),
        "level": int(layout_arrays["layout_level"]),
        "bottle_type": world.BOTTLE_TYPES[bt].name,
        "bottle_pos": [round(float(v), 6) for v in layout_arrays["layout_bottle_pos"]],
        "bottle_yaw": round(float(layout_arrays["layout_bottle_yaw"]), 6),
        "rail_start": [round(float(v), 6) for v in layout_arrays["layout_rail_start"]],
        "score": int(stage),
        "success": bool(stage == 4),
        "length": int(length),
        "regrasps": int(np.sum(np.diff(phase) < 0)),
    }


# ---- writing -------------------------------------------------------------------------------


def _seed_timestamp(seed: int) -> str:
    """A fixed, seed-derived 'creation' time so identical runs give identical bytes."""
    t = datetime.datetime(2000, 1, 1, tzinfo=datetime.timezone.utc) + datetime.timedelta(seconds=int(seed) % 10**8)
    return t.isoformat(timespec="seconds")


def write(out, kept: list[dict], summary: dict, config: dict, overwrite: bool = False) -> Path:
    """Write the kept episodes as a native dataset at `out` (atomically, deterministic bytes)."""
    import jaxact.datasets as jd

    out = Path(out)
    if not kept:
        raise ValueError(f"sims.collect: no successful episode to write to {out} "
                         f"({summary['attempts']} attempts, final stages {summary['final_stage_counts']})")
    if out.exists() and not overwrite:
        raise ValueError(f"sims.collect: {out} already exists (pass --overwrite)")
    image_size = config.get("image_size") or 0
    render_shape = None
    if not image_size and config.get("render_size"):
        r = config["render_size"]
        render_shape = (r, r) if isinstance(r, int) else tuple(r)
    extra = {"collect": {**config, **{k: v for k, v in summary.items()}},
             "layout_fields": list(LAYOUT_FIELDS),
             # The name training looks the renderer up by (jaxact.datasets.renderers).
             "renderer": RENDERER_NAME}
    # write_dataset is atomic (temp dir, then rename); the seed's stamp instead of the wall
    # clock makes identical runs give identical bytes.
    jd.write_dataset(out, kept, GHOST, source=SOURCE, extra_meta=extra, render_shape=render_shape,
                     overwrite=overwrite, created=_seed_timestamp(config.get("seed", 0)))
    return out


def collect(out, episodes: int, environments: Sequence[str] = ("A", "B"), seed: int = 0,
            batch: int = 8, image_size: int = 0, cameras: Sequence[str] = GHOST.cameras,
            split: str = "id", render_size: int | None = None, overwrite: bool = False,
            progress: bool = True, recipe: str | None = None) -> Path:
    """Generate and write a dataset (the CLI's work); returns its path."""
    envs = _check_environments(environments)
    kept, summary = collect_episodes(episodes, envs, seed, batch, image_size, cameras, split,
                                     progress=progress)
    config = {"recipe": recipe, "episodes": int(episodes), "environments": envs, "seed": int(seed),
              "batch": int(batch), "image_size": int(image_size), "cameras": list(cameras),
              "split": split, "render_size": render_size, "expert": "sims.expert.Expert",
              "timeout_s": None}
    return write(out, kept, summary, config, overwrite=overwrite)


def ensure_dataset(recipe: str = "quickstart", out=None, progress: bool = True) -> Path:
    """The dataset of `recipe` at `out` (default data/<recipe>), generated first if missing."""
    import jaxact.datasets as jd
    from sims import recipes

    r = recipes.get(recipe)
    out = Path(out) if out is not None else Path("data") / recipe
    if out.exists():
        try:
            ds = jd.open_dataset(out)
        except ValueError as e:
            raise ValueError(f"ensure_dataset: {out} exists but is not a readable dataset ({e}); "
                             f"remove it to regenerate") from None
        made_by = ds.meta.get("extra", {}).get("collect", {}).get("recipe")
        if made_by != recipe:
            raise ValueError(f"ensure_dataset: {out} exists but was not made by recipe {recipe!r} "
                             f"(made by {made_by!r}); remove it or pick another path")
        return out
    return collect(out, progress=progress, recipe=recipe, **r.kwargs())


def main(argv: Sequence[str] | None = None) -> int:
    from sims import recipes

    p = OneLineParser(prog="python -m sims.collect", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="dataset directory to write, e.g. data/smoke")
    p.add_argument("--recipe", choices=recipes.names(), help="a named recipe (other flags override)")
    p.add_argument("--episodes", type=int, help="successful episodes to keep (default 64)")
    p.add_argument("--environments", help="comma-separated, e.g. A,B (default A,B)")
    p.add_argument("--seed", type=int)
    p.add_argument("--batch", type=int, help="episodes rolled in parallel (default 8)")
    p.add_argument("--image-size", type=int,
                   help="stored camera images (square, px); 0 = store sim state only (default 0, the smoke recipe)")
    p.add_argument("--render-size", type=int, help="with --image-size 0: the size to re-render at")
    p.add_argument("--split", choices=("id", "ood"), help="layout split (default id)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    kw = recipes.get(a.recipe).kwargs() if a.recipe else recipes.get("smoke").kwargs()
    for key, val in (("episodes", a.episodes), ("environments", a.environments), ("seed", a.seed),
                     ("batch", a.batch), ("image_size", a.image_size), ("split", a.split),
                     ("render_size", a.render_size)):
        if val is not None:
            kw[key] = val
    try:
        path = collect(a.out, overwrite=a.overwrite, progress=not a.no_progress, recipe=a.recipe, **kw)
    except ValueError as e:
        print(f"sims.collect: {e}", file=sys.stderr)
        return 2
    import jaxact.datasets as jd

    ds = jd.open_dataset(path)
    c = ds.meta["extra"]["collect"]
    print(f"wrote {path}: {ds.num_episodes} episodes, {int(ds.episode_lengths.sum())} frames; "
          f"{c['attempts']} attempts, failure rate {c['failure_rate']:.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
