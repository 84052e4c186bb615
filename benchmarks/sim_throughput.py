"""Throughput of the bottle-recovery sim: physics steps/s, control steps/s, camera frames/s.

    python benchmarks/sim_throughput.py --quick                 # CPU: 1 and 16 worlds
    python benchmarks/sim_throughput.py --worlds 1 64 1024 4096 16384   # GPU

Every world gets its own random layout (ID and OOD, environments A and B). Control steps run as
one jitted `lax.scan` over `--steps` control steps (each `substeps` physics steps) with the
robot tracking a slowly moving arm target, so the numbers exclude Python dispatch. Camera frames
are `env.observe` with the three cameras (skipped when sims.render is missing). Prints a table
and writes JSON (`--json`).
"""

from __future__ import annotations

import argparse
import copy
import importlib
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import sims  # noqa: E402  (sets XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402


def _timed(fn, *args, repeats: int):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn(*args))
    return out, compile_s, (time.perf_counter() - t0) / repeats


def measure(n: int, steps: int, image_size: int | None, repeats: int,
            iterations: int | None = None) -> dict:
    env = sims.make("bottle_recovery", image_size=image_size)
    if iterations is not None:  # profiling ablation: the shipped model keeps its own settings
        env = copy.copy(env)
        opt = env.mjx_model.opt.replace(iterations=iterations, ls_iterations=iterations)
        env.mjx_model = env.mjx_model.replace(opt=opt)
    keys = jax.random.split(jax.random.PRNGKey(n), n)
    split_ood = jnp.arange(n) % 2 == 1

    def layout(k, ood):
        a = env.sample_layout(k, "id", None)
        b = env.sample_layout(k, "ood", None)
        return jax.tree_util.tree_map(lambda x, y: jnp.where(ood, y, x), a, b)

    lay = jax.jit(jax.vmap(layout))(keys, split_ood)
    state = jax.jit(jax.vmap(env.reset))(keys, lay)
    hold = jax.vmap(env.joint_state)(state)

    @jax.jit
    def rollout(state):
        def body(s, t):
            a = hold.at[:, 2].add(0.2 * jnp.sin(0.05 * t)).at[:, 9].set(0.02)
            return jax.vmap(env.step)(s, a), None

        return jax.lax.scan(body, state, jnp.arange(steps, dtype=jnp.float32))[0]

    out, compile_s, dt = _timed(rollout, state, repeats=repeats)
    diverged = int(jnp.sum(out.diverged))
    row = {
        "worlds": n,
        "control_steps": steps,
        "substeps": env.substeps,
        "step_compile_s": round(compile_s - dt, 2),
        "rollout_s": dt,
        "control_steps_per_s": n * steps / dt,
        "physics_steps_per_s": n * steps * env.substeps / dt,
        "diverged_worlds": diverged,
        "solver_iterations": int(env.mjx_model.opt.iterations),
    }
    if image_size:
        try:
            importlib.import_module("sims.render")
        except ImportError as e:  # the renderer is a separate module
            row["camera_frames_per_s"] = None
            row["render_note"] = f"sims.render unavailable: {e}"
        else:
            obs = jax.jit(jax.vmap(env.observe))
            _, rc, rdt = _timed(obs, out, repeats=repeats)
            row["render_compile_s"] = round(rc - rdt, 2)
            row["camera_frames_per_s"] = n * len(env.cameras) * 1.0 / rdt
            row["image_size"] = image_size
    return row


def main(argv=None) -> None:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
    p.add_argument("--steps", type=int, default=50, help="control steps per timed rollout")
    p.add_argument("--image-size", type=int, default=64, help="0 disables the camera timing")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--iterations", type=int, default=None,
                   help="profiling ablation: override the solver's (ls_)iterations")
    p.add_argument("--quick", action="store_true", help="CPU smoke: 1 and 16 worlds, 10 steps, 32x32")
    p.add_argument("--json", default=None, help="output path (default benchmarks/sim_throughput_<backend>.json)")
    args = p.parse_args(argv)
    if args.quick:
        args.worlds, args.steps, args.repeats = [1, 16], 10, 1
        args.image_size = min(args.image_size, 32) if args.image_size else 0
    backend = jax.default_backend()
    rows = []
    print(f"backend={backend} devices={jax.devices()}")
    print(f"{'worlds':>7} {'physics/s':>12} {'control/s':>11} {'frames/s':>10} {'compile s':>9} {'diverged':>8}")
    for n in args.worlds:
        r = measure(n, args.steps, args.image_size or None, args.repeats, args.iterations)
        rows.append(r)
        fr = r.get("camera_frames_per_s")
        print(f"{n:>7} {r['physics_steps_per_s']:>12.4g} {r['control_steps_per_s']:>11.4g} "
              f"{(f'{fr:.4g}' if fr else '-'):>10} {r['step_compile_s']:>9} {r['diverged_worlds']:>8}",
              flush=True)
    out = {
        "benchmark": "sim_throughput",
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "command": " ".join([os.path.basename(sys.argv[0])] + (argv if argv is not None else sys.argv[1:])),
        "backend": backend,
        "devices": [str(d) for d in jax.devices()],
        "machine": platform.platform(),
        "cpu_count": os.cpu_count(),
        "rows": rows,
    }
    path = args.json or os.path.join(os.path.dirname(__file__), f"sim_throughput_{backend}.json")
    atomic_write_json(path, out, indent=2)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
