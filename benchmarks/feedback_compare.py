"""Issue 16's experiment: feedback arms compared round by round, paired on their monitors' layouts.

    python benchmarks/feedback_compare.py /tmp/feedback_expert /tmp/feedback_uniform \
        --png feedback_arms.png --json feedback_arms.json

Each argument is a `python -m jaxact.feedback` output directory (its --out): one arm of the
experiment, all arms from the same starting policy with the same number of new demonstrations
and training steps per round (the expert arm at the policy's failures, the uniform control arm
at uniformly drawn layouts). Every round's monitor evaluates on the same layouts in every arm
(`--monitor-seed`, environment B), so for each round and split (ID, OOD) this prints each arm's
success and score with 95% intervals over layouts, the first arm minus each other arm on the
same layouts (paired difference, McNemar's exact test), and each arm's round r minus its round
0, with the new demonstrations each round added; with `--by neck` (or offset, bottle, cabinet,
level: compare_evals.py's groups) each paired difference also per group. Arms whose monitors
saw different layouts are refused: that comparison would not be paired. The plot: success per round, one line per arm,
ID and OOD.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import compare_evals  # noqa: E402
from jaxact import intervals  # noqa: E402
from jaxact._cli import OneLineParser  # noqa: E402
from jaxact._files import atomic_write_json  # noqa: E402

SPLITS = ("id", "ood")


def arm_rounds(out: Path) -> dict[int, Path]:
    """{round: its monitor's eval.json} of one feedback directory, finished rounds only."""
    if not out.is_dir():
        raise ValueError(f"{out}: no such feedback directory (python -m jaxact.feedback --out)")
    found = {int(d.name.split("_")[1]): d / "monitor" / "eval.json"
             for d in out.glob("round_[0-9][0-9]") if (d / "round.json").exists()}
    if 0 not in found:
        raise ValueError(f"{out}: no finished round 0 (round_00/round.json)")
    return dict(sorted(found.items()))


def added(out: Path, round_: int) -> dict | None:
    rec = json.loads((out / f"round_{round_:02d}" / "round.json").read_text())
    a = rec.get("added")
    return None if not a else {k: a[k] for k in ("added", "unique_layouts", "n_cells",
                                                 "max_cell_share") if k in a}


def _paired(a: dict, b: dict, by: Sequence[str]) -> dict:
    """compare_evals.compare of two monitors, with the same per group of each grouping in `by`
    (under "by": {grouping: {group: comparison}}; groups without layouts left out)."""
    out = compare_evals.compare(a, b)
    if by:
        out["by"] = {g: {name: compare_evals.compare(a, b, mask)
                         for name, mask in compare_evals.groups(a["layouts"], g) if mask.any()}
                     for g in by}
    return out


def compare_arms(outs: list[Path], by: Sequence[str] = ()) -> dict:
    """The experiment's table: per round and split, each arm, A - other arms, round r - 0
    (each paired difference also per group of the groupings `by`: compare_evals.GROUPINGS)."""
    rounds = [arm_rounds(o) for o in outs]
    common = sorted(set.intersection(*(set(r) for r in rounds)))
    names = [str(o) for o in outs]
    # every monitor read once: side[split][arm][round]
    side = {split: [{r: compare_evals.load_side(str(arm[r]), split) for r in common}
                    for arm in rounds] for split in SPLITS}
    for split in SPLITS:
        ref = side[split][0][0]
        for arm in side[split]:
            for r in common:
                compare_evals.check_same_layouts(ref, arm[r])
    doc = {"arms": names, "rounds": {}}
    for r in common:
        by_split = {}
        for split in SPLITS:
            arms = side[split]
            row = {"arms": {}, "first_minus": {}, "minus_round0": {}}
            for name, arm in zip(names, arms):
                ep = arm[r]["episodes"]
                row["arms"][name] = {
                    "success": intervals.cluster_bootstrap(ep["success"].astype(float)).to_dict(),
                    "score": float(ep["score"].astype(float).mean())}
                if r:
                    row["minus_round0"][name] = _paired(arm[r], arm[0], by)
            for name, arm in zip(names[1:], arms[1:]):
                row["first_minus"][name] = _paired(arms[0][r], arm[r], by)
            by_split[split] = row
        by_split["added"] = {n: added(o, r) for n, o in zip(names, outs)} if r else None
        doc["rounds"][str(r)] = by_split
    return doc


def format_doc(doc: dict) -> str:
    lines = []
    first = Path(doc["arms"][0]).name
    for r, by in doc["rounds"].items():
        lines.append(f"round {r}" + ("" if r == "0" else "; added: " + "; ".join(
            f"{Path(n).name} {a['added']} episodes at {a['unique_layouts']} layouts"
            for n, a in by["added"].items() if a)))
        for split in SPLITS:
            row = by[split]
            for name, v in row["arms"].items():
                lines.append(f"  {split:<4} {Path(name).name:<28} success "
                             f"{compare_evals._pct(v['success'])} (n={v['success']['n']}), "
                             f"score {v['score']:.2f}")
            for name, c in row["first_minus"].items():
                lines.append(f"  {split:<4} A = {first}, B = {Path(name).name}:")
                lines += _paired_lines(c)
            for name, c in row["minus_round0"].items():
                lines.append(f"  {split:<4} A = {Path(name).name} round {r}, B = its round 0:")
                lines += _paired_lines(c)
    return "\n".join(lines)


def _paired_lines(c: dict) -> list[str]:
    return ["    " + compare_evals.format_row("paired", c)] + [
        "      " + compare_evals.format_row(name, g)
        for groups in c.get("by", {}).values() for name, g in groups.items()]


def plot(path: Path, doc: dict) -> None:
    from jaxact.plots import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    rounds = [int(r) for r in doc["rounds"]]
    for ax, split in zip(axes, SPLITS):
        for k, name in enumerate(doc["arms"]):
            e = [doc["rounds"][str(r)][split]["arms"][name]["success"] for r in rounds]
            x = np.asarray(rounds) + 0.06 * (k - (len(doc["arms"]) - 1) / 2)
            ax.errorbar(x, [100 * v["value"] for v in e],
                        yerr=[[100 * (v["value"] - v["lo"]) for v in e],
                              [100 * (v["hi"] - v["value"]) for v in e]],
                        marker="os^v"[k % 4], capsize=3, label=f"{Path(name).name} (n={e[0]['n']})")
        ax.set_title(f"{split.upper()} (monitor layouts, paired)")
        ax.set_xlabel("feedback round (0 = the starting policy)")
        ax.set_xticks(rounds)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("success, % [95% CI over layouts]")
    save_figure(fig, path)


def main(argv=None) -> int:
    p = OneLineParser(prog="python benchmarks/feedback_compare.py",
                      description=__doc__.split("\n\n")[0])
    p.add_argument("arms", nargs="+", help="jaxact.feedback output directories (the first is A)")
    p.add_argument("--png", default="", help="write the per-round success plot here")
    p.add_argument("--json", default="", help="write the table here")
    p.add_argument("--by", choices=compare_evals.GROUPINGS, action="append", default=[],
                   help="also each paired difference per group (repeatable), e.g. neck")
    a = p.parse_args(argv)
    try:
        doc = compare_arms([Path(x) for x in a.arms], by=a.by)
    except ValueError as e:
        print(f"feedback_compare: error: {e}", file=sys.stderr)
        return 2
    print(format_doc(doc))
    if a.json:
        atomic_write_json(Path(a.json), doc)
    if a.png:
        plot(Path(a.png), doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
