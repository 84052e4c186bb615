"""A flag mistake on any of our command lines is one line on stderr and exit 2 (argparse's own
parser prints its whole usage first): every parser is jaxact._cli.OneLineParser."""

import re
from pathlib import Path

import pytest

from jaxact import plots
from sims import collect

ROOT = Path(__file__).resolve().parents[1]
# Scripts meant to run where jaxact may not be importable keep plain argparse: the numpy
# latency benchmark (run on a robot's computer) and the profile reader (any machine with a trace).
STANDALONE = {"benchmarks/numpy_latency.py", "benchmarks/profile_summary.py"}


def test_every_parser_is_the_one_line_parser():
    plain = []
    for path in sorted([*ROOT.glob("jaxact/**/*.py"), *ROOT.glob("sims/**/*.py"),
                        *ROOT.glob("benchmarks/*.py")]):
        rel = path.relative_to(ROOT).as_posix()
        if rel == "jaxact/_cli.py" or rel in STANDALONE:
            continue
        if re.search(r"argparse\.ArgumentParser\(", path.read_text()):
            plain.append(rel)
    assert plain == []


@pytest.mark.parametrize("main, argv, message", [
    (collect.main, ["--out", "unused", "--episodes", "abc"],
     "python -m sims.collect: error: argument --episodes: invalid int value: 'abc' (see --help)"),
    (plots.main, ["--bogus"],
     "python -m jaxact.plots: error: the following arguments are required: cmd (see --help)"),
])
def test_a_flag_mistake_is_one_line_and_exit_2(capsys, tmp_path, monkeypatch, main, argv,
                                                message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.splitlines() == [message]
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_benchmarks_bad_episode_cut_is_refused_before_anything_compiles(capsys):
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import rollout_throughput

    from conftest import refused_by
    refused_by(capsys, rollout_throughput.main, ["--full-episodes", "4", "--episode-steps", "0"],
               r"error: --episode-steps 0: expected a positive number of control steps "
               r"\(see --help\)$")
