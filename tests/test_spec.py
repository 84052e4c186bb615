import pytest

from jaxact.spec import GHOST, RobotSpec


def test_ghost_spec_round_trips_and_has_the_papers_layout():
    assert GHOST.state_dim == 10 and GHOST.rail_dims == (0, 1) and GHOST.fps == 50
    assert GHOST.cameras == ("head_left", "head_right", "wrist") and GHOST.ft_dim == 6
    assert RobotSpec.from_json(GHOST.to_json()) == GHOST


def test_bad_specs_are_clear_errors():
    with pytest.raises(ValueError, match=r"rail dims \[3\] out of range for a 2-D state"):
        RobotSpec(joint_names=("a", "b"), rail_dims=(3,), cameras=(), fps=50)
    with pytest.raises(ValueError, match="unique"):
        RobotSpec(joint_names=("a", "a"), rail_dims=(0,), cameras=(), fps=50)
    with pytest.raises(ValueError, match="missing keys"):
        RobotSpec.from_dict({"joint_names": ["a"]})


def test_cpu_xla_flag_only_where_xla_knows_it(monkeypatch):
    from jaxact import _xla

    # jaxlib 0.11.2 aborts on the flag ("Unknown flag in XLA_FLAGS"); 0.10 needs it for MJX speed.
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: (0, 11))
    assert _xla.cpu_flags() == ""
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: (0, 10))
    assert _xla.cpu_flags() == _xla.CPU_FLAG
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: None)
    assert _xla.cpu_flags() == ""


def test_this_process_runs_with_the_flag_its_jaxlib_supports():
    import os

    from jaxact import _xla

    flags = os.environ.get("XLA_FLAGS", "")
    assert (_xla.FLAG_NAME in flags) == bool(_xla.cpu_flags())
