"""Does the pilot policy read the fallen bottle's neck direction from its cap? (issue 17)

    python benchmarks/pilot_cue.py --weights .carry/eps5000_s0_w20000.npz --episodes 128 \
        --json benchmarks/pilot_cue_d5000_w20000_cpu.json

Rolls the policy twice on evaluate's first N ID layouts (`--seed 0`, environment B, the same
layouts and reset keys as `python -m jaxact.evaluate --split id --seed 0`): once as the world is
drawn, once with the bottle's cap drawn in the body's colour (the neck's narrower shape stays;
the physics is untouched, only the cameras' pixels change: 2 per head camera at 64x64). Success
is then split by the neck's direction (towards +X or -X, `cos(bottle_yaw) >= 0`, as the expert
splits) and compared paired by layout.

    python benchmarks/pilot_cue.py --cap-pixels 64,96 --episodes 64 \
        --json benchmarks/pilot_cue_pixels_cpu.json

counts instead, on the same layouts' first frames, how many pixels the cap covers in each
camera at each image size (the pixels that change when it is drawn in the body's colour), split
by the neck's direction: the size of the cue a policy at that resolution can read.

    python benchmarks/pilot_cue.py --compare benchmarks/pilot_cue_d5000r96_w17460_cpu.json \
        benchmarks/pilot_cue_d5000_w20000_cpu.json

compares two finished runs of this script on the same layouts (two policies, e.g. two image
sizes), A minus B, paired by layout, per neck direction, as drawn and capless; nothing rolls.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import jaxact  # noqa: E402,F401  (XLA flags before jax)
from jaxact._cli import OneLineParser  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402
import compare_evals  # noqa: E402
from compare_evals import groups, read_json  # noqa: E402  (the neck split, one definition)


def capless(env):
    """A copy of `env` with every bottle variant's cap drawn in its body's colour.

    A new object, never an edit of `env`: a compiled rollout closes over its env's tables and
    is cached by the env (`rollout._build`), so recolouring an env in place after one rollout
    would silently reuse the drawn program (it did on 2026-12-25: the in-process capless row
    came out equal to the drawn one, episode for episode)."""
    import copy

    import mujoco

    def geom(name):
        return mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)

    cap, body = geom("bottle_cap_vis"), geom("bottle_body_vis")
    rgba = env._tables["geom_rgba"]
    new = copy.copy(env)
    new._tables = {**env._tables, "geom_rgba": rgba.at[:, cap].set(rgba[:, body])}
    return new


def first_id_layouts(env, episodes: int):
    """evaluate's first N ID layouts and reset keys (`--split id --seed 0`, environment B)."""
    from jaxact.evaluate import layout_reset_keys

    lay = env.eval_layouts(0, episodes, split="id", environment="B", ood="all")
    return lay, layout_reset_keys({"id": lay}, 0)["id"][:episodes]


def neck_rows(bottle_yaw) -> list[tuple[str, np.ndarray]]:
    """The rows every table here has: all layouts, then compare_evals' neck split."""
    yaw = np.asarray(bottle_yaw)
    return [("all", np.ones(len(yaw), bool)), *groups({"bottle_yaw": yaw}, "neck")]


def roll(pol, episodes: int, cap: bool) -> dict:
    import jax

    import sims
    from jaxact import rollout

    env = sims.make("bottle_recovery", image_size=None)
    if not cap:
        env = capless(env)
    lay, keys = first_id_layouts(env, episodes)
    t0 = time.perf_counter()
    res = rollout.run(pol, env, lay, jax.random.PRNGKey(0), env.episode_length, keys=keys)
    score = np.asarray(res.score)  # waits for the rollout (JAX dispatches asynchronously)
    print(f"{'cap drawn' if cap else 'capless'}: rolled {episodes} worlds in "
          f"{time.perf_counter() - t0:.0f} s", flush=True)
    return {"score": score, "bottle_yaw": np.asarray(lay.bottle_yaw)}


def cap_pixels(episodes: int, sizes: list[int]) -> dict:
    """Per camera and image size: the first frame's pixels that the cap covers, per layout."""
    import jax

    import sims

    env = sims.make("bottle_recovery", image_size=None)
    lay, keys = first_id_layouts(env, episodes)
    frames = {}
    for drawn in (True, False):
        e = env if drawn else capless(env)
        for size in sizes:
            first = jax.vmap(lambda k, l, s=size, e=e: e.render_qpos(e.reset(k, l).data.qpos, l,
                                                                     image_size=s))
            frames[drawn, size] = np.asarray(jax.jit(first)(keys, lay))
    yaw = np.asarray(lay.bottle_yaw)
    out = {"cameras": list(env.cameras), "bottle_yaw": yaw.tolist(), "sizes": {}}
    for size in sizes:
        px = np.any(frames[True, size] != frames[False, size], axis=-1).sum(axis=(2, 3))
        rows = {}
        for name, m in neck_rows(yaw):
            rows[name] = {"layouts": int(m.sum()),
                          "mean_pixels": dict(zip(env.cameras, px[m].mean(0).round(3).tolist())),
                          "min_pixels": dict(zip(env.cameras, px[m].min(0).tolist())),
                          "max_pixels": dict(zip(env.cameras, px[m].max(0).tolist()))}
            print(f"{size}x{size} {name:<8} n={m.sum():<4} cap pixels, mean (min-max): " + ", ".join(
                f"{c} {px[m, i].mean():.2f} ({px[m, i].min()}-{px[m, i].max()})"
                for i, c in enumerate(env.cameras)), flush=True)
        out["sizes"][str(size)] = {"rows": rows, "pixels": px.tolist()}
    return out


def summarize(with_cap: dict, without: dict) -> dict:
    from jaxact import intervals

    out = {}
    for name, m in neck_rows(with_cap["bottle_yaw"]):
        a = (with_cap["score"][m] == 4).astype(float)
        b = (without["score"][m] == 4).astype(float)
        out[name] = {"layouts": int(m.sum()),
                     "success_with_cap": intervals.cluster_bootstrap(a).to_dict(),
                     "success_capless": intervals.cluster_bootstrap(b).to_dict(),
                     "capless_minus_cap": intervals.paired_difference(b, a).to_dict(),
                     "mcnemar_capless_vs_cap": intervals.mcnemar(b, a)}
    return out


def compare(a: dict, b: dict) -> dict:
    """Run `a` minus run `b` (two of this script's JSONs), paired by layout, per neck row and
    world (as drawn, capless): compare_evals' paired comparison of each (success and score,
    their differences, McNemar's counts: `a_only`, layouts only `a` solved)."""
    ya, yb = np.asarray(a["bottle_yaw"], float), np.asarray(b["bottle_yaw"], float)
    if ya.shape != yb.shape or not np.allclose(ya, yb, atol=1e-6):
        raise ValueError(f"not the same layouts ({ya.size} and {yb.size} episodes, bottle_yaw "
                         "differs): a paired comparison needs the same layouts")

    def side(doc, key):  # the shape compare_evals.compare reads
        score = np.asarray(doc[key])
        return {"episodes": {"score": score, "success": score == 4}}

    return {name: {world: compare_evals.compare(side(a, key), side(b, key), m)
                   for world, key in (("with_cap", "score_with_cap"), ("capless", "score_capless"))}
            for name, m in neck_rows(ya)}


def _read_run(path: str) -> dict:
    doc = read_json(path)
    missing = [k for k in ("score_with_cap", "score_capless", "bottle_yaw") if k not in doc]
    if missing:
        raise ValueError(f"{path}: expected a pilot_cue.py --weights run's JSON (no {missing[0]!r})")
    return doc


def main(argv=None) -> int:
    p = OneLineParser(prog="python benchmarks/pilot_cue.py")
    p.add_argument("--weights", help="a checkpoint or weights .npz")
    p.add_argument("--cap-pixels", default="", metavar="SIZES",
                   help="count the cap's pixels at these image sizes (e.g. 64,96) instead of rolling")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"),
                   help="two finished runs' JSONs: A minus B, paired by layout (nothing rolls)")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--json", default="", help="write the result here")
    a = p.parse_args(argv)
    if a.episodes < 2:
        p.error(f"--episodes {a.episodes}: expected at least 2")
    if a.compare:
        try:
            docs = [_read_run(f) for f in a.compare]
            rows = compare(*docs)
        except ValueError as e:
            p.error(f"--compare: {e}")
        for name, r in rows.items():
            for world, row in r.items():
                print(compare_evals.format_row(f"{name}, {world.replace('_', ' ')}", row))
        if a.json:
            atomic_write_json(a.json, {"a": a.compare[0], "b": a.compare[1], "rows": rows})
        return 0
    if a.cap_pixels:
        try:
            sizes = [int(x) for x in a.cap_pixels.split(",")]
        except ValueError:
            sizes = []
        if not sizes or min(sizes) < 8:
            p.error(f"--cap-pixels {a.cap_pixels}: expected image sizes like 64,96 (each >= 8)")
        out = cap_pixels(a.episodes, sizes)
        if a.json:
            atomic_write_json(a.json, {"episodes": a.episodes, "layouts": "evaluate --split id "
                                       "--seed 0 --environment B (first N), first frame", **out})
        return 0
    if not a.weights:
        p.error("--weights: required (or --cap-pixels SIZES)")
    if not Path(a.weights).exists():
        p.error(f"--weights {a.weights}: no such file or directory")
    from jaxact import policy as policy_lib

    pol = policy_lib.load(a.weights, exec="chunk:50")
    with_cap, without = roll(pol, a.episodes, True), roll(pol, a.episodes, False)
    rows = summarize(with_cap, without)
    for name, r in rows.items():
        c, n, d = r["success_with_cap"], r["success_capless"], r["capless_minus_cap"]
        m = r["mcnemar_capless_vs_cap"]
        print(f"{name:<8} n={r['layouts']:<4} cap {100 * c['value']:.1f}%  capless "
              f"{100 * n['value']:.1f}%  difference {100 * d['value']:+.1f} [{100 * d['lo']:+.1f}, "
              f"{100 * d['hi']:+.1f}] points, McNemar {m['a_only']} / {m['b_only']}, "
              f"p = {m['p_value']:.2g}")
    if a.json:
        atomic_write_json(a.json, {
            "weights": a.weights, "exec": "chunk:50", "episodes": a.episodes,
            "layouts": "evaluate --split id --seed 0 --environment B (first N)",
            "rows": rows, "score_with_cap": with_cap["score"].tolist(),
            "score_capless": without["score"].tolist(),
            "bottle_yaw": with_cap["bottle_yaw"].tolist()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
