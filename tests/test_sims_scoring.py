"""The rubric's stage logic (sims.scoring.update) on hand-made flag sequences, and the timeout
cut-off of a real (tiny-timeout) env."""

import numpy as np
import pytest

import sims  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp

from sims import layouts, scoring

SETTLE = 5
B = 4  # worlds per batch: the batch size of tests/test_sims_env.py's reset (shared compile cache)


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


@pytest.fixture(scope="module")
def settled_standing_bottle():
    """An env whose episodes time out after 5 control steps, and 4 copies of one world whose
    bottle stands upright on its board, released (gripper open) and at rest."""
    env = sims.make("bottle_recovery", image_size=None, timeout_s=0.1)
    assert env.episode_length == 5
    lay = layouts.make_layout(0, 1, 2, 0, 0.0, 0.0)
    lay = jax.tree_util.tree_map(lambda x: jnp.repeat(x[None], B, 0), lay)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(0), B), lay)
    top = jax.vmap(layouts.board_top)(lay.environment, lay.level)
    bq = env.bottle_qpos_id
    q = s.data.qpos.at[:, bq + 2].set(top + layouts.bottle_half_height(lay.bottle_type) + 0.0005)
    q = q.at[:, bq + 3:bq + 7].set(jnp.array([1.0, 0.0, 0.0, 0.0]))
    s = s._replace(data=s.data.replace(qpos=q))
    hold = jax.vmap(env.joint_state)(s)
    for _ in range(25):  # settle (the episode has long timed out: nothing is scored)
        s = step(s, hold)
    assert (np.asarray(s.score.stage) == 0).all()
    return env, step, s, hold


def test_scoring_stops_at_the_timeout(settled_standing_bottle):
    """Stage 4 needs `settle_steps` consecutive settled steps; with the count one step short of
    it at t = episode_length - 1 the last live step completes it, one more step short it can
    only complete after the cut-off (t < episode_length), which never counts."""
    env, step, settled, hold = settled_standing_bottle
    n, short = env.episode_length, env.settle_steps
    # world: (first t, settled steps still missing for stage 4)
    start_t = jnp.array([0, 0, -1, n], jnp.int32)
    missing = jnp.array([n, n + 1, n + 1, 1], jnp.int32)
    s = settled._replace(t=start_t, score=scoring.ScoreState(
        jnp.full(B, 3, jnp.int32), (short - missing).astype(jnp.int32)))
    stages, counts = [], []
    for _ in range(n + 3):
        s = step(s, hold)
        stages.append(np.asarray(s.score.stage))
        counts.append(np.asarray(s.score.settle_count))
    stages, counts = np.stack(stages), np.stack(counts)
    assert not np.asarray(s.diverged).any()
    # World 0: n live steps, n settled steps missing: stage 4 on the last live step.
    assert stages[:, 0].tolist() == [3] * (n - 1) + [4] * 4
    # World 2 (one step further from its timeout) needs n + 1 and gets them: the bottle stays
    # settled, so world 1's only difference is that its last step came after the cut-off.
    assert stages[:, 2].tolist() == [3] * n + [4] * 3
    # World 1 stops one short; after the timeout its count is frozen (neither counted on nor
    # reset), and so is its stage.
    assert (stages[:, 1] == 3).all()
    assert counts[n - 1:, 1].tolist() == [short - 1] * 4
    # World 3 starts timed out: nothing changes, not even by one step.
    assert (stages[:, 3] == 3).all() and (counts[:, 3] == short - 1).all()
    assert np.asarray(s.t).tolist() == (np.asarray(start_t) + n + 3).tolist()

