"""Two finished evaluations of the same layouts, compared episode by episode (issue 17's pilot
arms, run on different days, machines or checkpoints).

    python benchmarks/compare_evals.py runs/a/final_chunk50/eval.json \
        benchmarks/pilot_eps_d2500_h200_2026-12-22.json:d2500more_step4000_chunk50 \
        --split id --by offset --json cmp.json

Each side is a `jaxact.evaluate` eval.json, or FILE:KEY for one entry of a committed pilot JSON
(its "evaluations" map, with "per_episode" and "layouts"); the first policy row is compared
(evaluate lists the policies before the reference rows). The layouts must be the same, field by
field: a paired comparison of different layouts would be meaningless, so that is refused.
Prints each side's success and score with 95% intervals over layouts, their paired difference
and McNemar's exact test, and with --by the same per group (start offset along X in 3 cm bands,
bottle type, cabinet, level, or the fallen bottle's neck direction: towards +X or -X, the two
mirrored motions the expert demonstrates).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from jaxact import intervals  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402

OFFSET_BANDS_M = (-0.03, 0.0, 0.03)  # the bands' inner edges: < -3, -3..0, 0..+3, > +3 cm
GROUPINGS = ("offset", "bottle", "cabinet", "level", "neck")


def read_json(path: str) -> dict:
    """A JSON file's content, or a ValueError that names the file and what is wrong."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{path}: no such file")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e.msg}, line {e.lineno})") from None


def load_side(spec: str, split: str) -> dict:
    """{"name", "episodes": {field: array}, "layouts": {field: array}} of one side."""
    path, _, key = spec.partition(":")
    doc = read_json(path)
    if key:
        evals = doc.get("evaluations", {})
        if key not in evals:
            raise ValueError(f"{path}: no evaluation {key!r} (has {', '.join(evals) or 'none'})")
        doc, episodes_key = evals[key], "per_episode"
    else:
        episodes_key = "episodes"
    if episodes_key not in doc or "layouts" not in doc:
        raise ValueError(f"{spec}: expected {episodes_key!r} and 'layouts' (an evaluate "
                         "eval.json, or FILE:KEY of a pilot JSON)")
    label = next(iter(doc[episodes_key]))
    by_split = doc[episodes_key][label]
    if split not in by_split or split not in doc["layouts"]:
        raise ValueError(f"{spec}: no {split!r} episodes (has {', '.join(by_split)})")
    return {"name": f"{spec} [{label}]",
            "episodes": {k: np.asarray(v) for k, v in by_split[split].items()},
            "layouts": {k: np.asarray(v) for k, v in doc["layouts"][split].items()}}


def check_same_layouts(a: dict, b: dict) -> None:
    for field in sorted(set(a["layouts"]) | set(b["layouts"])):
        if field not in a["layouts"] or field not in b["layouts"]:
            raise ValueError(f"layouts: only one side has {field!r}")
        x, y = a["layouts"][field], b["layouts"][field]
        if x.shape != y.shape:
            raise ValueError(f"layouts: {field} has shape {x.shape} in {a['name']} but {y.shape} "
                             f"in {b['name']}: not the same layouts")
        if not np.allclose(x, y, atol=1e-6):
            i = int(np.argwhere(~np.isclose(x, y, atol=1e-6).reshape(len(x), -1).all(1))[0, 0])
            raise ValueError(f"layouts: {field} differs at layout {i} ({x[i].tolist()} vs "
                             f"{y[i].tolist()}): not the same layouts")


def groups(layouts: dict, by: str) -> list[tuple[str, np.ndarray]]:
    """(name, mask) of each group of layouts."""
    if by == "offset":
        off = layouts["rail_start"][:, 0] - layouts["bottle_pos"][:, 0]
        edges = (-np.inf, *OFFSET_BANDS_M, np.inf)
        names = ("< -3 cm", "-3 to 0 cm", "0 to +3 cm", "> +3 cm")
        return [(n, (off >= lo) & (off < hi)) for n, lo, hi in zip(names, edges[:-1], edges[1:])]
    if by == "neck":  # bottle_yaw: the neck's heading (0 = +X); the expert splits on cos >= 0
        plus = np.cos(layouts["bottle_yaw"]) >= 0
        return [("neck +X", plus), ("neck -X", ~plus)]
    field = {"bottle": "bottle_type"}.get(by, by)
    values = layouts[field]
    return [(f"{by} {v}", values == v) for v in np.unique(values)]


def compare(a: dict, b: dict, mask: np.ndarray | None = None) -> dict:
    m = np.ones(len(a["episodes"]["success"]), bool) if mask is None else mask
    sa = a["episodes"]["success"][m].astype(float)
    sb = b["episodes"]["success"][m].astype(float)
    ca = a["episodes"]["score"][m].astype(float)
    cb = b["episodes"]["score"][m].astype(float)
    return {"layouts": int(m.sum()),
            "success_a": intervals.cluster_bootstrap(sa).to_dict(),
            "success_b": intervals.cluster_bootstrap(sb).to_dict(),
            "success_difference": intervals.paired_difference(sa, sb).to_dict(),
            "score_a": float(ca.mean()), "score_b": float(cb.mean()),
            "score_difference": intervals.paired_difference(ca, cb).to_dict(),
            "mcnemar": intervals.mcnemar(sa, sb)}


def _pct(d: dict) -> str:
    return f"{100 * d['value']:.1f}% [{100 * d['lo']:.1f}, {100 * d['hi']:.1f}]"


def format_row(name: str, r: dict) -> str:
    d, m = r["success_difference"], r["mcnemar"]
    return (f"{name:<14} n={r['layouts']:<5} A {_pct(r['success_a'])}  B {_pct(r['success_b'])}  "
            f"A-B {100 * d['value']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}] points, "
            f"McNemar {m['a_only']} / {m['b_only']}, p = {m['p_value']:.2g}; score "
            f"{r['score_a']:.2f} vs {r['score_b']:.2f}, A-B {r['score_difference']['value']:+.2f} "
            f"[{r['score_difference']['lo']:+.2f}, {r['score_difference']['hi']:+.2f}]")


def main(argv=None) -> int:
    p = OneLineParser(prog="python benchmarks/compare_evals.py",
                      description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="eval.json, or FILE:KEY of a pilot JSON")
    p.add_argument("b", help="the same, on the same layouts")
    p.add_argument("--split", default="id", help="id, ood or train (default id)")
    p.add_argument("--by", choices=GROUPINGS, action="append", default=[],
                   help="also compare per group (repeatable)")
    p.add_argument("--json", default="", help="write the comparison here")
    a = p.parse_args(argv)
    try:
        side_a, side_b = load_side(a.a, a.split), load_side(a.b, a.split)
        check_same_layouts(side_a, side_b)
    except ValueError as e:
        print(f"compare_evals: error: {e}", file=sys.stderr)
        return 2
    out = {"a": side_a["name"], "b": side_b["name"], "split": a.split,
           "all": compare(side_a, side_b), "by": {}}
    print(f"A = {side_a['name']}\nB = {side_b['name']}\n{a.split} split, 95% intervals over "
          "layouts (cluster bootstrap), paired on the same layouts")
    print(format_row("all", out["all"]))
    for by in a.by:
        out["by"][by] = {}
        for name, mask in groups(side_a["layouts"], by):
            if mask.any():
                out["by"][by][name] = r = compare(side_a, side_b, mask)
                print(format_row(name, r))
    if a.json:
        atomic_write_json(a.json, out)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
