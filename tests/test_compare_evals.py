"""benchmarks/compare_evals.py on two synthetic evaluations of the same layouts: the paired
counts and intervals against a direct computation; different layouts are refused."""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compare_evals  # noqa: E402


def _eval_doc(success, score, layouts) -> dict:
    """The parts of a jaxact.evaluate eval.json that a comparison reads."""
    return {"episodes": {"policy (eps, step 1)": {"id": {"success": success, "score": score}},
                         "scripted expert": {"id": {"success": [True] * len(success),
                                                    "score": [4] * len(success)}}},
            "layouts": {"id": layouts}}


def _layouts(n: int, rng) -> dict:
    bottle_x = rng.uniform(0.5, 2.5, n)
    return {"bottle_pos": np.stack([bottle_x, np.full(n, 0.65), np.full(n, 0.633)], 1).tolist(),
            "rail_start": np.stack([bottle_x + rng.uniform(-0.06, 0.06, n), np.full(n, 0.45)],
                                   1).tolist(),
            "bottle_type": rng.integers(0, 2, n).tolist(),
            "bottle_yaw": (rng.uniform(-0.5, 0.5, n) + np.pi * rng.integers(0, 2, n)).tolist()}


def test_paired_counts_and_groups_match_a_direct_computation(tmp_path, capsys):
    rng = np.random.default_rng(3)
    n = 200
    lay = _layouts(n, rng)
    sa, sb = rng.random(n) < 0.5, rng.random(n) < 0.3
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_eval_doc(sa.tolist(), np.where(sa, 4, 1).tolist(), lay)))
    # the second side as one entry of a pilot JSON (FILE:KEY)
    pilot = {"evaluations": {"run_b": {**_eval_doc(sb.tolist(), np.where(sb, 4, 0).tolist(), lay)}}}
    pilot["evaluations"]["run_b"]["per_episode"] = pilot["evaluations"]["run_b"].pop("episodes")
    (tmp_path / "pilot.json").write_text(json.dumps(pilot))
    out = tmp_path / "cmp.json"
    assert compare_evals.main([str(a), f"{tmp_path / 'pilot.json'}:run_b", "--by", "offset",
                               "--by", "bottle", "--by", "neck", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    r = doc["all"]
    assert r["mcnemar"]["a_only"] == int(np.sum(sa & ~sb))
    assert r["mcnemar"]["b_only"] == int(np.sum(~sa & sb))
    assert abs(r["success_difference"]["value"] - (sa.mean() - sb.mean())) < 1e-12
    assert abs(r["score_difference"]["value"] - (np.where(sa, 4, 1) - np.where(sb, 4, 0)).mean()) < 1e-12
    assert "[policy (eps, step 1)]" in doc["a"]  # the policy row, not the expert's
    offset = np.asarray(lay["rail_start"])[:, 0] - np.asarray(lay["bottle_pos"])[:, 0]
    bands = doc["by"]["offset"]
    assert sum(g["layouts"] for g in bands.values()) == n
    assert bands["> +3 cm"]["layouts"] == int(np.sum(offset >= 0.03))
    far = offset >= 0.03
    assert abs(bands["> +3 cm"]["success_a"]["value"] - sa[far].mean()) < 1e-12
    bottle = np.asarray(lay["bottle_type"])
    assert doc["by"]["bottle"]["bottle 1"]["layouts"] == int(np.sum(bottle == 1))
    # the neck's direction from its heading, computed another way: the x of the unit heading
    minus_x = np.asarray([np.real(np.exp(1j * y)) < 0 for y in lay["bottle_yaw"]])
    neck = doc["by"]["neck"]
    assert neck["neck -X"]["layouts"] == int(minus_x.sum()) and 0 < minus_x.sum() < n
    assert abs(neck["neck -X"]["success_b"]["value"] - sb[minus_x].mean()) < 1e-12
    assert "McNemar" in capsys.readouterr().out


def test_different_layouts_or_a_missing_entry_are_one_line_errors(tmp_path, capsys):
    rng = np.random.default_rng(0)
    lay = _layouts(10, rng)
    moved = json.loads(json.dumps(lay))
    moved["rail_start"][7][0] += 0.01
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_eval_doc([True] * 10, [4] * 10, lay)))
    b.write_text(json.dumps(_eval_doc([False] * 10, [0] * 10, moved)))
    assert compare_evals.main([str(a), str(b)]) == 2
    err = capsys.readouterr().err.strip()
    assert "rail_start differs at layout 7" in err and len(err.splitlines()) == 1
    assert compare_evals.main([str(a), f"{a}:missing"]) == 2
    assert "no evaluation 'missing' (has none)" in capsys.readouterr().err
    assert compare_evals.main([str(a), str(tmp_path / "nope.json")]) == 2
    assert "no such file" in capsys.readouterr().err
