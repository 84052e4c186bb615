"""The rubric's stage logic (sims.scoring.update) on hand-made flag sequences."""

import numpy as np

import sims  # noqa: F401  (sets XLA flags before jax)
import jax.numpy as jnp

from sims import scoring

SETTLE = 5


def _flags(grasped=False, upright=False, on_shelf=False, released=False, at_rest=False):
    b = lambda v: jnp.asarray(v)  # noqa: E731
    return scoring.StageFlags(b(grasped), b(upright), b(on_shelf), b(released), b(at_rest))


def _run(seq, live=True):
    s = scoring.init()
    stages = []
    for f in seq:
        s = scoring.update(s, f, jnp.asarray(live), SETTLE)
        stages.append(int(s.stage))
    return stages


GRASP = _flags(grasped=True)
GRASP_UP = _flags(grasped=True, upright=True)
PLACED = _flags(grasped=True, upright=True, on_shelf=True)
RESTING = _flags(upright=True, on_shelf=True, released=True, at_rest=True)


def test_full_episode_reaches_four_after_settling():
    stages = _run([GRASP, GRASP_UP, PLACED] + [RESTING] * SETTLE)
    assert stages == [1, 2, 3, 3, 3, 3, 3, 4]


def test_stages_are_cumulative_not_skippable():
    # An upright bottle on the shelf that was never grasped (e.g. the start of an episode with a
    # standing bottle) scores nothing; upright before any grasp does not count either.
    assert _run([RESTING] * (SETTLE + 2)) == [0] * (SETTLE + 2)
    assert _run([_flags(upright=True), GRASP]) == [0, 1]
    # Upright counts only while held.
    assert _run([GRASP, _flags(upright=True)]) == [1, 1]
    # On the shelf counts only after upright-while-grasped.
    assert _run([GRASP, PLACED]) == [1, 3]  # upright & grasped & on shelf in one step: 2 then 3
    assert _run([GRASP, _flags(grasped=True, on_shelf=True)]) == [1, 1]


def test_settling_must_be_uninterrupted():
    wobble = _flags(upright=True, on_shelf=True, released=True, at_rest=False)
    stages = _run([GRASP, GRASP_UP, PLACED] + [RESTING] * (SETTLE - 1) + [wobble] + [RESTING] * (SETTLE - 1))
    assert max(stages) == 3
    assert _run([GRASP, GRASP_UP, PLACED] + [RESTING] * (SETTLE - 1) + [wobble] + [RESTING] * SETTLE)[-1] == 4
    # Falling over after release keeps the stage reached (3), never 4.
    fallen = _flags(released=True, at_rest=True)
    assert _run([GRASP, GRASP_UP, PLACED, RESTING, fallen] + [fallen] * SETTLE)[-1] == 3


def test_stage_never_decreases_and_freezes_when_not_live():
    stages = _run([GRASP, GRASP_UP, _flags(), _flags()])
    assert stages == [1, 2, 2, 2]
    assert _run([GRASP, GRASP_UP], live=False) == [0, 0]


def test_timeout_is_scaled_from_the_paper():
    # 5 min over a ~100 s mean teleoperated episode = ~3x; 3x the ~10 s sim task = 30 s.
    assert scoring.PAPER_MEAN_EPISODE_S == 70 * 3600 / 2500
    assert scoring.TIMEOUT_S == round(scoring.NOMINAL_TASK_S * 300 / scoring.PAPER_MEAN_EPISODE_S)
    assert np.isclose(scoring.TIMEOUT_S, 30.0)
