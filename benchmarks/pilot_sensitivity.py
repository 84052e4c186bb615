"""Does the pilot's policy generalise around its own demonstrations, or replay them?

The pilot (issue 17) succeeds on 75% of its own training layouts (`--split train`) and on 24% of
fresh in-distribution layouts. This script rolls the policy of a weights file (`python -m
jaxact.checkpoint weights`) on demonstrated layouts exactly as they were demonstrated, and again
with one thing changed at a time, paired layout by layout:

- `own`: the demonstration's layout and reset key (the fit probe);
- `noise`: the same layout, a fresh reset key (another arm start pose within the reset noise);
- `dx+C` / `dx-C`: the carriage starts C cm further along +X / -X (the rail offset the paper
  is about; the demonstrations' own offsets span +-6 cm);
- `yaw+D`: the fallen bottle turned D degrees about the vertical;
- `shift+C`: the bottle and the carriage both C cm along +X (the same relative start; only
  where the shelf's walls and standing bottles are, as seen from the arm, changes);
- `img+P` / `img-P`: the demonstration's layout and reset key, but every camera image the policy
  sees translated P pixels along its width (edges replicated), the scene itself unchanged:
  does a pixel's shift alone (about what 1 cm of carriage does to the head cameras at 64x64)
  break the policy, i.e. does it key on pixel positions rather than on the geometry?
- `heldout`: as many fresh in-distribution layouts, `python -m jaxact.evaluate --split id
  --seed 0`'s first ones with its reset keys (paired with that evaluation episode by episode).

`--exec chunk:50,chunk:10,ensemble` runs every condition in each execution mode.

The demonstrations' layouts are regenerated from the dataset's collection seed (sims.collect's
layout and rollout streams); which attempts the expert kept (and hence which dataset episode an
attempt is) comes from re-rolling the expert on them here, and only episodes of the checkpoint's
training split are used.

    python benchmarks/pilot_sensitivity.py --weights .carry/pilot_weights_20000.npz \\
        --attempts 48 --conditions own,noise,dx+1,dx-1,yaw+5,shift+1 --json out.json
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxact import _xla  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402

_xla.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxact import evaluate, intervals  # noqa: E402
from jaxact import policy as policy_lib  # noqa: E402
from sims import collect  # noqa: E402
import sims  # noqa: E402


def demonstrated(meta: dict, seed: int, attempts: int, env, log):
    """(layouts, reset keys, dataset ids) of the training-split demonstrations among the
    collection's first `attempts` attempts: the expert is rolled again to learn which it kept."""
    lay = collect.sample_layouts(seed, 0, attempts, ("A", "B"))
    keys = collect.episode_keys_for(seed, 0, attempts)
    t0 = time.perf_counter()
    ok = np.asarray(evaluate.expert_fn(env)(lay, keys)["success"])
    log(f"expert re-rolled on attempts 0-{attempts - 1}: {int(ok.sum())} kept "
        f"({time.perf_counter() - t0:.0f} s)")
    dataset_id = np.cumsum(ok) - 1  # the kept attempts are the dataset's episodes in order
    train = set(int(i) for i in meta["data"]["dataset"]["episodes"])
    pick = np.array([a for a in range(attempts) if ok[a] and int(dataset_id[a]) in train])
    reset = jnp.stack([collect.episode_keys(keys[a])[0] for a in pick])
    return jax.tree_util.tree_map(lambda x: x[pick], lay), reset, dataset_id[pick]


@dataclasses.dataclass(frozen=True)
class ShiftedCameras(policy_lib.PolicyCore):
    """A policy core whose camera images are translated `pixels` along their width first."""

    pixels: int = 0

    def _images(self, obs):
        imgs = super()._images(obs)  # (n_cam, H, W, 3) uint8
        p = abs(self.pixels)
        padded = jnp.pad(imgs, ((0, 0), (0, 0), (p, p), (0, 0)), mode="edge")
        return padded[:, :, p - self.pixels: p - self.pixels + imgs.shape[2]]


def image_shifted(pol, pixels: int):
    """The same policy seeing every camera `pixels` to the side (positive: content moves right)."""
    core = ShiftedCameras(**{f.name: getattr(pol.core, f.name)
                             for f in dataclasses.fields(policy_lib.PolicyCore)}, pixels=pixels)
    return policy_lib.Policy(core, pol.params, pol.meta, pol.step_number, pol.source)


NUMBER = r"[+-][0-9]+(?:\.[0-9]+)?"
CHANGE = re.compile(rf"(dx|yaw|shift)({NUMBER})")  # a layout change of C cm or D degrees
IMAGE_SHIFT = re.compile(r"img[+-][0-9]+")  # camera images translated P pixels


def known_condition(name: str) -> bool:
    return (name in ("own", "noise", "heldout") or IMAGE_SHIFT.fullmatch(name) is not None
            or CHANGE.fullmatch(name) is not None)


def perturb(lay, keys, name: str):
    """The layouts and reset keys of one condition (see the module doc)."""
    if name == "own" or IMAGE_SHIFT.fullmatch(name):
        return lay, keys
    if name == "noise":
        return lay, jax.random.split(jax.random.PRNGKey(12345), keys.shape[0])
    m = CHANGE.fullmatch(name)
    if m is None:
        raise ValueError(f"unknown condition {name!r} (own, noise, dx+C, dx-C, yaw+D, shift+C, "
                         "img+P, img-P, heldout)")
    kind, v = m.group(1), float(m.group(2))
    if kind == "dx":
        return lay._replace(rail_start=lay.rail_start.at[:, 0].add(v / 100)), keys
    if kind == "yaw":
        return lay._replace(bottle_yaw=lay.bottle_yaw + np.deg2rad(v)), keys
    if kind == "shift":
        return lay._replace(rail_start=lay.rail_start.at[:, 0].add(v / 100),
                            bottle_pos=lay.bottle_pos.at[:, 0].add(v / 100)), keys
    raise AssertionError(kind)


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--attempts", type=int, default=48)
    ap.add_argument("--conditions", default="own,noise,dx+1,dx-1,yaw+5,shift+1")
    ap.add_argument("--exec", default="chunk:50",
                    help="execution mode(s), comma-separated: each runs every condition")
    ap.add_argument("--json", required=True)
    args = ap.parse_args(argv)
    log = lambda m: print(f"[{time.strftime('%H:%M:%S')}] {m}", flush=True)  # noqa: E731

    modes = args.exec.split(",")
    bad = [c for c in args.conditions.split(",") if not known_condition(c)]
    if bad:  # said before minutes of loading and re-rolling the expert
        print(f"pilot_sensitivity: unknown condition(s) {bad} (own, noise, dx+C, dx-C, yaw+D, "
              "shift+C, img+P, img-P, heldout)", file=sys.stderr)
        return 2
    try:
        pol = policy_lib.load(args.weights, exec=modes[0])
    except ValueError as e:  # not a weights file / run, or a bad mode: one line, exit 2
        print(f"pilot_sensitivity: {e}", file=sys.stderr)
        return 2
    seed = 0  # the pilot's collection seed (benchmarks/study_data.env)
    env = sims.make("bottle_recovery", image_size=None)
    lay, keys, ids = demonstrated(pol.meta, seed, args.attempts, env, log)
    log(f"{len(ids)} training-split demonstrations: dataset episodes {ids.tolist()}")
    out = Path(args.json)
    doc = {"weights": str(args.weights), "step": pol.step_number, "exec": args.exec,
           "dataset_episodes": ids.tolist(), "device": str(jax.devices()[0]), "conditions": {}}
    for mode in modes:
        cfg = evaluate.EvalConfig(checkpoint=args.weights, exec=mode)
        fn = evaluate.policy_fn(pol.with_exec(mode), env, cfg, env.episode_length)
        base = None  # McNemar against this mode's first condition, layout by layout
        for name in args.conditions.split(","):
            if name == "heldout":  # evaluate --split id --seed 0's first layouts and reset keys
                held = evaluate.EvalConfig(checkpoint=args.weights, split="id",
                                           episodes=len(ids), seed=0)
                sets = evaluate.layout_sets(env, held)
                l2, k2 = sets["id"], evaluate.layout_reset_keys(sets, held.seed)["id"]
            else:
                l2, k2 = perturb(lay, keys, name)
            run = fn
            if name.startswith("img"):  # the policy itself changes: its own compilation
                run = evaluate.policy_fn(image_shifted(pol.with_exec(mode), int(name[3:])), env,
                                         cfg, env.episode_length)
            t0 = time.perf_counter()
            res = {k: np.asarray(v) for k, v in run(l2, k2).items()}  # one batch: one compilation
            succ = res["success"].astype(float)
            row = {"exec": mode, "condition": name,
                   "success": intervals.cluster_bootstrap(succ).to_dict(),
                   "score_mean": float(res["score"].mean()),
                   "histogram": [int(np.sum(res["score"] == s)) for s in range(5)],
                   "per_episode_score": res["score"].astype(int).tolist(),
                   "seconds": round(time.perf_counter() - t0, 1)}
            if base is None:
                base = res
            else:
                row["vs_first_mcnemar"] = intervals.mcnemar(base["success"], res["success"])
            label = name if len(modes) == 1 else f"{mode} {name}"
            doc["conditions"][label] = row
            e = row["success"]
            log(f"{label:>16}: success {100 * e['value']:.1f}% [{100 * e['lo']:.1f}, "
                f"{100 * e['hi']:.1f}] score {row['score_mean']:.2f} (n={len(ids)}) hist "
                f"{row['histogram']} ({row['seconds']} s)")
            out.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
