"""Policy-in-the-loop throughput: control steps per second of `jaxact.rollout.run`.

    python benchmarks/rollout_throughput.py --quick                      # CPU smoke
    python benchmarks/rollout_throughput.py --worlds 4096 --configs sim:chunk:10 sim:ensemble \
        --steps 100 --json out.json                                      # GPU

Each config is PRESET:EXEC (quickstart | sim; ensemble | chunk:K) at 64x64 cameras, with a
policy of that preset's architecture and random weights (throughput does not depend on what
the weights learned; statistics and envelope come from a synthetic dataset's pipeline).
Episodes never end early (untrained), so every world runs every step. Beside them, the same
run times the env alone (no policy, no cameras) and the renderer alone at the same world
count, and each config's own pieces alone (`parts`: one policy query, one `emit`, one contact
check), so that the rollout's time can be attributed by measurement, not subtraction. The
inference precision is the preset's (`--precision` overrides; PRESET:EXEC@PRECISION sets one
config's, e.g. `sim:chunk:10 sim:chunk:10@bf16` times both in one run, the way the study's
bf16-trained policies act). A rollout compiles once per (config, world count); its
compile time is reported separately.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jaxact  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402
from jaxact.config import PRECISIONS, PRESETS, preset as make_preset  # noqa: E402
from jaxact.execution import ExecMode  # noqa: E402

IMAGE = 64


def make_policy(preset: str, exec_mode: str, precision: str | None = None,
                encoding: str | None = None):
    """A Policy of `preset`'s architecture with random weights, built without training."""
    import jaxact.datasets as jd
    from jaxact import policy as policy_lib
    from jaxact.checkpoint import CHECKPOINT_SCHEMA
    from jaxact.datasets.synthetic import make_episodes
    from jaxact.models.act import init_params
    from jaxact.spec import GHOST

    kw = {"precision": precision} if precision else {}
    if encoding:
        kw["encoding"] = encoding
    cfg = make_preset(preset, **kw)
    act_cfg = cfg.act_config(len(GHOST.cameras), GHOST.state_dim, GHOST.ft_dim, GHOST.action_dim)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "ds")
        jd.write_dataset(path, make_episodes(4, length=(60, 80), image_shape=(IMAGE, IMAGE),
                                             seed=0), GHOST, source="synthetic")
        pipe = jd.BatchPipeline(jd.open_dataset(path), encoding=cfg.encoding, chunk=cfg.chunk,
                                batch_size=2, threads=0)
        meta = {"schema_version": CHECKPOINT_SCHEMA, "config": cfg.to_dict(),
                "act_config": dataclasses.asdict(act_cfg), "image_shape": [IMAGE, IMAGE],
                "data": pipe.meta()}
    params = init_params(act_cfg, 0, (IMAGE, IMAGE))
    return policy_lib.from_checkpoint(params, meta, exec_mode, 0, f"random {preset}")


def _layouts(env, n: int):
    return env.eval_layouts(0, n, split="id")


def time_rollout(pol, env, n: int, steps: int, contacts: bool, compile_only: bool = False) -> dict:
    from jaxact import rollout

    lay = _layouts(env, n)
    if compile_only:  # fill the persistent compilation cache only (a warm phase)
        t0 = time.perf_counter()
        rollout.precompile(pol, env, lay, steps=steps, contacts=contacts)
        return {"compile_s": time.perf_counter() - t0}
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    ep = jax.block_until_ready(rollout.run(pol, env, lay, key, steps=steps, contacts=contacts))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    ep = jax.block_until_ready(rollout.run(pol, env, lay, jax.random.PRNGKey(1), steps=steps,
                                           contacts=contacts))
    run_s = time.perf_counter() - t0
    done_early = int(np.sum(np.asarray(ep.steps) < steps))
    return {"compile_and_first_s": first, "run_s": run_s,
            "control_steps_per_s": n * steps / run_s, "queries_per_world": int(np.asarray(ep.queries)[0]),
            "episodes_ended_early": done_early, "diverged": int(np.sum(np.asarray(ep.diverged)))}


def profile_rollout(pol, env, n: int, steps: int, contacts: bool, log_dir: str,
                    top: int = 30) -> dict:
    """One rollout (its program compiled already) under the profiler: how busy the accelerator
    was (the kernels' summed time, set beside the row's wall time: the rest is the GPU waiting,
    e.g. on a loop predicate copied to the host) and the top kernels. On a CPU the summary is
    of the host's op events, which nest (a while loop holds its body's ops): `busy_s` there
    counts them twice over and means nothing; the figure is for a GPU's kernel streams."""
    from profile_summary import profile

    from jaxact import rollout

    lay = _layouts(env, n)  # the timed run's shapes: its jitted program, no new compile
    t0 = time.perf_counter()
    s = profile(lambda: rollout.run(pol, env, lay, jax.random.PRNGKey(2), steps=steps,
                                    contacts=contacts),
                log_dir, repeats=1, top=top, title=f"rollout {n} worlds x {steps} steps")
    return {"traced_wall_s": time.perf_counter() - t0, "busy_s": s["total_us"] / 1e6,
            **{k: s[k] for k in ("where", "kernels", "by_primitive", "by_scope", "rows")}}


def time_full_episodes(env, n: int, encodings, exec_mode: str, precision: str | None,
                       preset: str = "sim", compile_only: bool = False,
                       steps: int | None = None) -> dict:
    """The study's evaluation cost: `n` worlds of `preset` to the episode's end for each
    encoding, one after the other, the wall time counted from building the policy (so it holds
    every compilation; run it with an empty compilation cache for the cold figure). Random
    weights never reach stage 4, so every episode runs to the timeout: the worst case. The
    encodings share one compiled program (the encoding is a traced argument of the policy), so
    only the first row holds a compilation. `steps` cuts the episodes short (a CPU smoke)."""
    from jaxact import rollout

    lay = _layouts(env, n)
    t_all = time.perf_counter()
    per = {}
    for enc in encodings:
        t0 = time.perf_counter()
        pol = make_policy(preset, exec_mode, precision, encoding=enc)
        if compile_only:  # fill the persistent compilation cache only (rollout.run's program)
            rollout.precompile(pol, env, lay, steps=steps)
            per[enc] = {"compile_s": round(time.perf_counter() - t0, 1)}
            print(json.dumps({"encoding": enc, **per[enc]}), flush=True)
            continue
        ep = jax.block_until_ready(rollout.run(pol, env, lay, jax.random.PRNGKey(0), steps=steps))
        ran = np.asarray(ep.steps)
        per[enc] = {"wall_s": round(time.perf_counter() - t0, 1),
                    "env_steps": int(ran.sum()), "max_steps": int(ran.max())}
        print(json.dumps({"encoding": enc, **per[enc]}), flush=True)
    total = time.perf_counter() - t_all
    if compile_only:
        return {"config": f"{preset}:{exec_mode} compile only", "worlds": n, "encodings": per,
                "total_wall_s": round(total, 1)}
    return {"config": f"{preset}:{exec_mode} full episodes", "worlds": n, "episode_length":
            steps or env.episode_length, "encodings": per, "total_wall_s": round(total, 1),
            "env_steps_per_s_overall": sum(v["env_steps"] for v in per.values()) / total}


# The "swept" env-only row: every rail and arm joint's target moves +-SWEEP_AMP (m or rad)
# around the start pose with a SWEEP_PERIOD-step sinusoid, as a policy's targets move the arm:
# a held pose may be cheaper physics (fewer contacts, quicker solves) than a rollout's.
SWEEP_AMP, SWEEP_PERIOD = 0.3, 50


def time_env_only(env, n: int, steps: int, compile_only: bool = False,
                  sweep: bool = False) -> dict:
    from sims.facts import JOINTS

    lay = _layouts(env, n)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    joints = np.asarray(JOINTS.rails_and_arm)

    @jax.jit
    def run(keys, lay):
        s = jax.vmap(env.reset)(keys, lay)
        hold = jax.vmap(env.joint_state)(s)

        def body(s, t):
            if not sweep:  # the held row's program as before the swept row existed
                return jax.vmap(env.step)(s, hold), None
            wave = SWEEP_AMP * jnp.sin(2 * jnp.pi * t / SWEEP_PERIOD)
            return jax.vmap(env.step)(s, hold.at[:, joints].add(wave)), None

        xs = jnp.arange(steps) if sweep else None
        return jax.lax.scan(body, s, xs, length=steps)[0].data.qpos

    t0 = time.perf_counter()
    if compile_only:
        run.lower(keys, lay).compile()
        return {"compile_s": time.perf_counter() - t0}
    jax.block_until_ready(run(keys, lay))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(run(keys, lay))
    dt = time.perf_counter() - t0
    return {"compile_and_first_s": first, "run_s": dt, "control_steps_per_s": n * steps / dt}


def _ms_per_call(fn, *args, repeats: int = 5, compile_only: bool = False) -> float | None:
    """Milliseconds per call of the jitted `fn`, after one call that compiles it (with
    `compile_only`, only the compilation: None)."""
    if compile_only:
        fn.lower(*args).compile()
        return None
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(*args))
    return 1e3 * (time.perf_counter() - t0) / repeats


def _reset_states(env, n: int):
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return jax.jit(jax.vmap(env.reset))(keys, _layouts(env, n))


def time_render_only(env, n: int, repeats: int, cameras, compile_only: bool = False) -> dict:
    s = _reset_states(env, n)
    fn = jax.jit(jax.vmap(lambda st: env.observe_as_trained(st, (IMAGE, IMAGE), cameras)["images"]))
    ms = _ms_per_call(fn, s, repeats=repeats, compile_only=compile_only)
    if ms is None:
        return {}
    dt = ms / 1e3
    return {"frames_per_s": n * len(cameras) / dt, "observations_per_s": n / dt}


def time_policy_parts(pol, env, n: int, repeats: int = 5, compile_only: bool = False) -> dict:
    """Where a rollout's time goes beside the env and the cameras: each per-world piece of
    `rollout.run`'s step, jitted and vmapped alone over `n` worlds (ms per call): one policy
    query (`PolicyCore.predict` on rendered observations), one control step's `emit` (pop and
    decode the next action), and one step's arm-shelf contact check."""
    core, params = pol.core, pol.params
    s = _reset_states(env, n)
    obs = jax.jit(jax.vmap(lambda st: env.observe_as_trained(st, core.input_image_shape,
                                                             core.cameras)))(s)
    carry = jax.jit(jax.vmap(core.init))(obs)
    lowdim = {"state": jax.jit(jax.vmap(env.joint_state))(s)}
    predict = jax.jit(jax.vmap(core.predict, in_axes=(None, 0, 0)))
    emit = jax.jit(jax.vmap(core.emit, in_axes=(None, 0, 0)))
    contacts = jax.jit(jax.vmap(env.shelf_contacts))
    kw = {"repeats": repeats, "compile_only": compile_only}
    return {"query_ms": _ms_per_call(predict, params, carry, obs, **kw),
            "emit_ms": _ms_per_call(emit, params, carry, lowdim, **kw),
            "contacts_ms": _ms_per_call(contacts, s, **kw)}


def main(argv=None) -> int:
    import sims

    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", type=int, nargs="+", default=[4096])
    p.add_argument("--configs", nargs="+", default=["sim:chunk:10", "sim:ensemble"],
                   help="PRESET:EXEC[@PRECISION] entries, e.g. sim:chunk:10 sim:chunk:10@bf16 "
                        "quickstart:ensemble")
    p.add_argument("--steps", type=int, default=100, help="control steps per rollout")
    p.add_argument("--precision", default=None, help="override the presets' precision")
    p.add_argument("--no-contacts", action="store_true", help="skip the arm-shelf contact checks")
    p.add_argument("--baselines", action="store_true",
                   help="also time env-only and render-only, and each config's policy query, "
                        "emit and contact check alone (`parts`, ms per call)")
    p.add_argument("--full-episodes", type=int, default=0, metavar="N",
                   help="instead: N worlds of --preset to the episode's end for each of "
                        "--encodings, wall time including compilation")
    p.add_argument("--encodings", default="abs,eps,chunk")
    p.add_argument("--exec", dest="exec_mode", default="chunk:10", help="with --full-episodes")
    p.add_argument("--preset", default="sim", help="with --full-episodes")
    p.add_argument("--episode-steps", type=int, default=None, metavar="T",
                   help="with --full-episodes: cut the episodes at T control steps (default: "
                        "the episode's length; a CPU smoke)")
    p.add_argument("--compile-only", action="store_true",
                   help="only compile every program the run would time (fills the persistent "
                        "compilation cache for a later run; a benchmark's warm phase)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace one rollout per config (after its timed run) into DIR/<row> "
                        "and add its kernel summary and busy time to the row")
    p.add_argument("--profile-top", type=int, default=30, help="kernels kept in a profile")
    p.add_argument("--quick", action="store_true", help="CPU smoke: 8 worlds, 10 steps")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    for c in a.configs:  # PRESET:EXEC[@PRECISION], checked before anything compiles
        spec, at, own_precision = c.partition("@")
        preset, colon, exec_mode = spec.partition(":")
        if not colon or preset not in PRESETS or (at and own_precision not in PRECISIONS):
            p.error(f"--configs {c}: expected PRESET:EXEC[@PRECISION] with PRESET one of "
                    f"{list(PRESETS)} and PRECISION one of {list(PRECISIONS)}")
        try:
            ExecMode.parse(exec_mode, make_preset(preset).chunk)
        except ValueError as e:
            p.error(f"--configs {c}: {e}")
    if a.precision is not None and a.precision not in PRECISIONS:
        p.error(f"--precision {a.precision}: expected one of {list(PRECISIONS)}")
    if a.episode_steps is not None and a.episode_steps < 1:
        p.error(f"--episode-steps {a.episode_steps}: expected a positive number of control steps")
    if a.quick:
        a.worlds, a.steps, a.configs, a.baselines = [8], 10, ["quickstart:chunk:5"], True
    env = sims.make("bottle_recovery", image_size=None)
    if a.full_episodes:
        r = time_full_episodes(env, a.full_episodes, a.encodings.split(","), a.exec_mode,
                               a.precision, a.preset, a.compile_only, a.episode_steps)
        r.update(device=str(jax.devices()[0]), jax=jax.__version__)
        print(json.dumps(r), flush=True)
        if a.json:
            atomic_write_json(a.json, r)
        return 0
    rows = []
    info = {"device": str(jax.devices()[0]), "backend": jax.default_backend(),
            "jax": jax.__version__, "python": platform.python_version(), "image": IMAGE,
            "steps": a.steps, "contacts": not a.no_contacts, "compile_only": a.compile_only,
            "xla_flags": os.environ.get("XLA_FLAGS", "")}
    print(json.dumps(info))
    co = a.compile_only

    def add(row):  # printed and written after every row: a run cut at its limit keeps them
        print(json.dumps(row), flush=True)
        rows.append(row)
        if a.json:
            atomic_write_json(a.json, {"info": info, "rows": rows})

    for n in a.worlds:
        for c in a.configs:  # the configs first: a run cut at its limit keeps the rollout rates
            spec, _, own_precision = c.partition("@")
            preset, exec_mode = spec.split(":", 1)
            pol = make_policy(preset, exec_mode, own_precision or a.precision)
            r = {"config": c, "worlds": n, "precision": pol.meta["config"]["precision"],
                 **time_rollout(pol, env, n, a.steps, not a.no_contacts, co)}
            if a.baselines:
                r["parts"] = time_policy_parts(pol, env, n, compile_only=co)
            if a.profile and not co:
                r["profile"] = profile_rollout(
                    pol, env, n, a.steps, not a.no_contacts,
                    os.path.join(a.profile, f"{c.replace(':', '_').replace('@', '_')}_{n}"),
                    a.profile_top)
            add(r)
        if a.baselines:
            add({"config": "env only", "worlds": n, **time_env_only(env, n, a.steps, co)})
            add({"config": f"env only, joints swept +-{SWEEP_AMP} over {SWEEP_PERIOD} steps",
                 "worlds": n, **time_env_only(env, n, a.steps, co, sweep=True)})
            add({"config": "render only (3 cameras, training path)", "worlds": n,
                 **time_render_only(env, n, 5, sims.env.GHOST.cameras, co)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
