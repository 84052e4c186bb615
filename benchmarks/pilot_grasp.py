"""How a policy's grasped-but-never-upright episodes fail (issue 17's pilot): where the pads
closed on the bottle, whether the bottle turned with the hand, and where it ended.

    python benchmarks/pilot_grasp.py --weights .carry/eps2500_s0_w14164.npz --episodes 128 \
        --save-trajectories /tmp/traj.npz --json benchmarks/pilot_grasp_w14164_cpu.json
    python benchmarks/pilot_grasp.py --trajectories /tmp/traj.npz /tmp/traj2.npz --json ...
        (no rollout; --first 128 --episodes 128 records evaluate's layouts 128-255)

Rolls the policy on evaluate's first N ID layouts (`--seed 0`, environment B, the same layouts
and reset keys as `python -m jaxact.evaluate --split id --seed 0`) recording every world's qpos,
then rebuilds each recorded state with MuJoCo's kinematics (the world's own model variant) and
measures, per episode: the pad midpoint's offset from the bottle's axis (radial) and along it
from the bottle's centre, shortly after the grasp; the bottle's tilt from vertical after the
grasp (does it turn with the hand?); whether it fell below its board (off the shelf).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import jaxact  # noqa: E402,F401  (XLA flags before jax)
from jaxact._cli import OneLineParser  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402

AFTER_GRASP = 5  # control steps after the grasp flag at which the grasp point is measured
TURN_CHECK = 60  # ... at which the bottle's tilt says whether it turned with the hand
FAR_ALONG_MM = 20.0
FELL_M = 0.05  # ended this far below where it lay: off the shelf


def record(weights: str, episodes: int, exec_mode: str, first: int = 0) -> dict:
    import jax

    import sims
    from jaxact import policy as policy_lib
    from jaxact import rollout
    from jaxact.evaluate import _take, layout_reset_keys

    pol = policy_lib.load(weights, exec=exec_mode)
    env = sims.make("bottle_recovery", image_size=None)
    # evaluate's layouts and keys are drawn for the whole set, so the first + N of them
    lay = env.eval_layouts(0, first + episodes, split="id", environment="B", ood="all")
    keys = layout_reset_keys({"id": lay}, 0)["id"][first:]
    lay = _take(lay, first, first + episodes)
    t0 = time.perf_counter()
    res = rollout.run(pol, env, lay, jax.random.PRNGKey(0), env.episode_length,
                      record=tuple(range(episodes)), keys=keys)
    traj = np.asarray(res.trajectories)  # waits for the rollout (JAX dispatches asynchronously)
    print(f"rolled {episodes} worlds in {time.perf_counter() - t0:.0f} s", flush=True)
    return {"traj": traj, "score": np.asarray(res.score),
            "stage_step": np.asarray(res.stage_step), "steps": np.asarray(res.steps),
            "bottle_type": np.asarray(lay.bottle_type), "environment": np.asarray(lay.environment),
            "layout_index": np.arange(first, first + episodes), "weights": weights,
            "exec": exec_mode}


def measure(rec: dict) -> dict[str, np.ndarray]:
    import mujoco

    import sims
    from sims import mjcf

    env = sims.make("bottle_recovery", image_size=None)
    b = env.bottle_qpos_id
    pads = [env.geom_ids["pad_left"], env.geom_ids["pad_right"]]
    models: dict = {}
    traj, score, stage = rec["traj"], rec["score"], rec["stage_step"]
    n = len(score)
    out = {k: np.full(n, np.nan) for k in ("radial_mm", "along_mm", "tilt_after_deg", "fell_m")}
    for i in range(n):
        end = int(min(rec["steps"][i], traj.shape[1]))
        z0 = traj[i, 0, b + 2]
        out["fell_m"][i] = z0 - traj[i, end - 1, b + 2]  # > 0: below where it lay
        g = int(stage[i, 0])
        if g < 0:
            continue
        key = (int(rec["environment"][i]), int(rec["bottle_type"][i]))
        if key not in models:
            models[key] = mujoco.MjModel.from_xml_string(mjcf.build_xml(*key))
        m, d = models[key], mujoco.MjData(models[key])

        def at(t):  # the bottle's centre and axis (neck up, as the rubric's) and the pad midpoint
            d.qpos[:] = traj[i, min(g + t, end - 1)]
            mujoco.mj_kinematics(m, d)
            return (d.xpos[env.bottle_body_id], d.xmat[env.bottle_body_id].reshape(3, 3)[:, 2],
                    (d.geom_xpos[pads[0]] + d.geom_xpos[pads[1]]) / 2)

        centre, axis, pad_mid = at(AFTER_GRASP)
        rel = pad_mid - centre
        along = float(rel @ axis)
        out["along_mm"][i] = along * 1000
        out["radial_mm"][i] = float(np.linalg.norm(rel - along * axis)) * 1000
        out["tilt_after_deg"][i] = np.degrees(np.arccos(np.clip(at(TURN_CHECK)[1][2], -1, 1)))
    return out


def summarize(rec: dict, per: dict) -> dict:
    from jaxact import intervals

    score = rec["score"]
    rows = {}
    for name, mask in (("success (4)", score == 4), ("grasped, never upright (1)", score == 1),
                       ("never grasped (0)", score == 0)):
        if not mask.any():
            continue
        row = {"episodes": int(mask.sum()),
               "fell_off_the_shelf": intervals.cluster_bootstrap(
                   (per["fell_m"][mask] > FELL_M).astype(float)).to_dict()}
        grasped = mask & np.isfinite(per["along_mm"])
        if grasped.any():
            far = (np.abs(per["along_mm"][grasped]) > FAR_ALONG_MM).astype(float)
            row.update({
                f"grasp_along_over_{FAR_ALONG_MM:.0f}mm": intervals.cluster_bootstrap(far).to_dict(),
                **{f"{k}_p10_p50_p90": np.percentile(per[k][grasped], [10, 50, 90]).round(1).tolist()
                   for k in ("along_mm", "radial_mm", "tilt_after_deg")}})
        rows[name] = row
    return rows


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default="")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--first", type=int, default=0, help="start at evaluate's layout K")
    p.add_argument("--exec", default="chunk:50")
    p.add_argument("--trajectories", nargs="*", default=[],
                   help="--save-trajectories files (of one policy): no rollout")
    p.add_argument("--save-trajectories", default="")
    p.add_argument("--json", default="")
    a = p.parse_args(argv)
    if not (a.trajectories or a.weights):
        p.error("pass --weights or --trajectories")
    try:  # a missing or wrong file: one line, exit 2
        if a.trajectories:
            parts = [dict(np.load(f, allow_pickle=False)) for f in a.trajectories]
            rec = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]
                   if k not in ("weights", "exec")}
            rec["weights"], rec["exec"] = str(parts[0]["weights"]), str(parts[0]["exec"])
        else:
            rec = record(a.weights, a.episodes, a.exec, a.first)
    except (OSError, ValueError, KeyError) as e:
        p.error(str(e))
    if a.save_trajectories and not a.trajectories:
        np.savez_compressed(a.save_trajectories, **rec)
    per = measure(rec)
    rows = summarize(rec, per)
    print(json.dumps(rows, indent=1))
    if a.json:
        doc = {"weights": rec["weights"], "exec": rec["exec"], "episodes": int(len(rec["score"])),
               "layouts": "evaluate --split id --seed 0 --environment B (layout_index)",
               "after_grasp_steps": AFTER_GRASP, "turn_check_steps": TURN_CHECK, "rows": rows,
               "per_episode": {"score": rec["score"].tolist(),
                               "layout_index": rec["layout_index"].tolist(),
                               **{k: np.round(v, 2).tolist() for k, v in per.items()}}}
        atomic_write_json(a.json, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
