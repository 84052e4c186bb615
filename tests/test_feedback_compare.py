"""benchmarks/feedback_compare.py on two synthetic feedback arms: the per-round rows and paired
differences against a direct computation; arms evaluated on different layouts are refused."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import feedback_compare  # noqa: E402

from conftest import refused_by  # noqa: E402

N = 120


def _layouts(rng) -> dict:
    x = rng.uniform(0.5, 2.5, N)
    return {"bottle_pos": np.stack([x, np.full(N, 0.65), np.full(N, 0.633)], 1).tolist(),
            "rail_start": np.stack([x + rng.uniform(-0.06, 0.06, N), np.full(N, 0.45)], 1).tolist(),
            "bottle_type": rng.integers(0, 2, N).tolist(),
            "bottle_yaw": rng.uniform(-3, 3, N).tolist()}


def _arm(root: Path, successes: list[dict], layouts: dict, added: int = 32) -> Path:
    """A feedback --out directory: round_RR/{round.json, monitor/eval.json} per round."""
    for r, by_split in enumerate(successes):
        d = root / f"round_{r:02d}"
        (d / "monitor").mkdir(parents=True)
        eps = {s: {"success": v.tolist(), "score": np.where(v, 4, 1).tolist()}
               for s, v in by_split.items()}
        (d / "monitor" / "eval.json").write_text(json.dumps(
            {"episodes": {f"policy (eps, step {r})": eps}, "layouts": layouts}))
        rec = {"round": r} if r == 0 else {
            "round": r, "added": {"added": added, "unique_layouts": added // 2, "n_cells": 4,
                                  "max_cell_share": 0.25}}
        (d / "round.json").write_text(json.dumps(rec))
    return root


def test_rounds_are_paired_by_layout_across_arms_and_against_round_0(tmp_path, capsys):
    rng = np.random.default_rng(0)
    lay = {s: _layouts(rng) for s in ("id", "ood")}
    draw = lambda p: {s: rng.random(N) < p for s in ("id", "ood")}
    start = draw(0.5)
    a_rounds = [start, draw(0.7)]
    b_rounds = [start, draw(0.55)]
    a = _arm(tmp_path / "feedback_expert", a_rounds, lay)
    b = _arm(tmp_path / "feedback_uniform", b_rounds, lay)
    out, png = tmp_path / "cmp.json", tmp_path / "cmp.png"
    assert feedback_compare.main([str(a), str(b), "--json", str(out), "--png", str(png)]) == 0
    text = capsys.readouterr().out
    assert "round 1; added: feedback_expert 32 episodes at 16 layouts" in text
    doc = json.loads(out.read_text())
    assert sorted(doc["rounds"]) == ["0", "1"]
    for split in ("id", "ood"):
        one = doc["rounds"]["1"][split]
        sa, sb = a_rounds[1][split], b_rounds[1][split]
        assert one["arms"][str(a)]["success"]["value"] == pytest.approx(sa.mean())
        d = one["first_minus"][str(b)]
        assert d["success_difference"]["value"] == pytest.approx(sa.mean() - sb.mean())
        assert d["mcnemar"]["a_only"] == int(np.sum(sa & ~sb))
        assert d["mcnemar"]["b_only"] == int(np.sum(~sa & sb))
        r0 = one["minus_round0"][str(a)]
        assert r0["success_difference"]["value"] == pytest.approx(sa.mean() - start[split].mean())
        assert doc["rounds"]["0"][split]["minus_round0"] == {}
    assert png.stat().st_size > 1000

    # --by neck: each paired difference also per neck direction, as computed here from the yaw
    by = tmp_path / "by.json"
    assert feedback_compare.main([str(a), str(b), "--by", "neck", "--json", str(by)]) == 0
    assert "      neck +X" in capsys.readouterr().out
    for split in ("id", "ood"):
        plus = np.cos(np.asarray(lay[split]["bottle_yaw"])) >= 0
        sa, sb = a_rounds[1][split], b_rounds[1][split]
        groups = json.loads(by.read_text())["rounds"]["1"][split]["first_minus"][str(b)]["by"]["neck"]
        for name, m in (("neck +X", plus), ("neck -X", ~plus)):
            assert groups[name]["layouts"] == int(m.sum())
            assert groups[name]["success_difference"]["value"] == pytest.approx(
                sa[m].mean() - sb[m].mean())
            assert groups[name]["mcnemar"]["a_only"] == int(np.sum(sa[m] & ~sb[m]))


def test_arms_on_other_layouts_or_without_round_0_are_refused(tmp_path, capsys):
    rng = np.random.default_rng(1)
    lay = {s: _layouts(rng) for s in ("id", "ood")}
    other = {s: _layouts(rng) for s in ("id", "ood")}
    succ = [{s: rng.random(N) < 0.5 for s in ("id", "ood")}] * 2
    a = _arm(tmp_path / "a", succ, lay)
    b = _arm(tmp_path / "b", succ, other)
    refused_by(capsys, feedback_compare.main, [str(a), str(b), "--json", str(tmp_path / "x.json")],
               r"layouts: .* differs at layout 0 .*not the same layouts")
    (tmp_path / "c").mkdir()
    refused_by(capsys, feedback_compare.main, [str(a), str(tmp_path / "c")],
               r"c: no finished round 0")
    refused_by(capsys, feedback_compare.main, [str(a), str(tmp_path / "nope")],
               r"nope: no such feedback directory")
    assert not (tmp_path / "x.json").exists()
