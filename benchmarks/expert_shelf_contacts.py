"""Arm-shelf penetrations of the scripted expert's episodes (sims.contacts on every frame).

    python benchmarks/expert_shelf_contacts.py --episodes 16 --batch 16 --seed 0

Rolls expert episodes on `sims.collect`'s layouts (environments A and B, ID), then measures
every recorded frame up to the episode's end with `sims.contacts.shelf_contacts`: per episode
the success (rubric 4, no divergence), the frames with an arm body inside a board or wall, the
deepest overlap, the bodies and phases involved. Writes JSON with `--json`.
"""

from __future__ import annotations

import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import sims  # noqa: E402  (sets XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from sims import collect, contacts  # noqa: E402
from sims import expert as ex  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402


def main(argv=None) -> int:
    ap = OneLineParser()
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--split", default="id")
    ap.add_argument("--json", default=None)
    ap.add_argument("--save", default=None, help="write the qpos, phases and layouts (npz)")
    args = ap.parse_args(argv)

    env = sims.make("bottle_recovery", image_size=None)
    bot = collect.expert_for(env)
    steps = bot.max_steps + collect.TAIL_STEPS
    parts = env.contact_parts

    def one(qpos, layout):
        model = env.world_model(layout)
        data = mjx.kinematics(model, mjx.make_data(model).replace(qpos=qpos))
        c = contacts.shelf_contacts(parts, data, layout)
        return c.bodies, c.max_depth, c.upper_board, c.support_board, c.other

    at = jax.jit(jax.vmap(jax.vmap(one, (0, None))))
    rows, saved, t0 = [], [], time.perf_counter()
    for first in range(args.first, args.first + args.episodes, args.batch):
        n = min(args.batch, args.first + args.episodes - first)
        lay = collect.sample_layouts(args.seed, first, n, ("A", "B"), args.split)
        keys = collect.episode_keys_for(args.seed, first, n)
        traj = jax.device_get(collect.run_episodes(env, bot, keys, lay, steps))
        bodies, depth, upper, support, other = jax.device_get(at(jnp.asarray(traj.qpos), lay))
        lay = jax.device_get(lay)
        if args.save:
            saved.append({"qpos": np.asarray(traj.qpos), "phase": np.asarray(traj.phase),
                          "stage": np.asarray(traj.stage), "action": np.asarray(traj.action),
                          **{"layout_" + k: np.asarray(getattr(lay, k)) for k in collect.LAYOUT_FIELDS}})
        for j in range(n):
            done = np.asarray(traj.done[j])
            length = int(np.argmax(done)) + 1 + collect.TAIL_STEPS if done.any() else steps
            b = bodies[j, :length]
            hit = b.any(-1)
            ph = np.asarray(traj.phase[j, :length])
            rows.append({
                "episode": first + j,
                "environment": int(lay.environment[j]), "level": int(lay.level[j]),
                "bottle_type": int(lay.bottle_type[j]),
                "success": bool(traj.final_stage[j] == 4 and not traj.diverged[j]),
                "length": length,
                "contact_frames": int(hit.sum()),
                "max_depth": float(depth[j, :length].max()),
                "upper": bool(upper[j, :length].any()), "support": bool(support[j, :length].any()),
                "other": bool(other[j, :length].any()),
                "bodies": sorted({parts.body_names[k] for k in np.flatnonzero(b.any(0))}),
                "phases": sorted({ex.PHASES[p] for p in ph[hit]}),
                "phase_depth": {ex.PHASES[p]: round(float(depth[j, :length][ph == p].max()), 4)
                                for p in np.unique(ph)},
                "rail_z_range": [float(traj.state[j, :length, 1].min()), float(traj.state[j, :length, 1].max())],
            })
        print(f"{first + n} episodes, {time.perf_counter() - t0:.0f} s", flush=True)
    ok = [r for r in rows if r["success"]]
    summary = {
        "episodes": len(rows), "success": len(ok),
        "successful_with_contacts": sum(r["contact_frames"] > 0 for r in ok),
        "max_depth": max(r["max_depth"] for r in rows),
        "max_depth_successful": max((r["max_depth"] for r in ok), default=None),
        "mean_length": float(np.mean([r["length"] for r in rows])),
        "seed": args.seed, "split": args.split, "wall_s": round(time.perf_counter() - t0, 1),
    }
    for r in rows:
        print(r)
    print(json.dumps(summary, indent=1))
    if args.save:
        np.savez_compressed(args.save, **{k: np.concatenate([b[k] for b in saved]) for k in saved[0]})
    if args.json:
        atomic_write_json(args.json, {"summary": summary, "episodes": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
