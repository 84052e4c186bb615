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
