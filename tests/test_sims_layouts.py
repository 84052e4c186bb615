"""Evaluation layouts (sims.layouts): the paper-style grid, independent evaluation sets per OOD
factor and the start-offset sweep. Layout arithmetic only: no MJX compilation."""

import numpy as np
import pytest

import sims  # noqa: F401  (sets XLA flags before jax)
import jax

from sims import layouts, mjcf, world

A, B_ENV = world.ENV_INDEX["A"], world.ENV_INDEX["B"]


def _np(lay):
    return layouts.Layout(*(np.asarray(x) for x in lay))


def _start_offsets(lay):
    """(dx, dz) of the carriage start from the centre of the training start distribution, the
    bottle's depth jitter and the yaw's tilt from the X axis (neck either way)."""
    # The level's working height: the shoulder SHOULDER_ABOVE_BOARD above its board (numpy).
    working_z = (world.board_top(lay.environment, lay.level) + layouts.SHOULDER_ABOVE_BOARD
                 - layouts.SHOULDER_ABOVE_LIFT - layouts.CARRIAGE_BASE_Z)
    dx = lay.rail_start[:, 0] - lay.bottle_pos[:, 0]
    dz = lay.rail_start[:, 1] - working_z
    depth = lay.bottle_pos[:, 1] - world.rail_distance(lay.environment) - world.FALLEN_DEPTH
    tilt = (lay.bottle_yaw + np.pi / 2) % np.pi - np.pi / 2
    return dx, dz, depth, tilt


def _check_training_distribution(lay):
    dx, dz, depth, tilt = _start_offsets(lay)
    n = len(dx)
    assert np.abs(dx).max() <= layouts.START_X_SPREAD + 1e-6
    assert np.abs(dz).max() <= 2 * layouts.START_Z_SIGMA + 1e-6
    assert np.abs(depth).max() <= 0.01 + 1e-6 and np.abs(tilt).max() <= layouts.YAW_SPREAD + 1e-6
    # Spread like the training draws (uniform dx: std = spread / sqrt 3; clipped normal dz), not
    # a constant: loose bounds for n >= 100 draws.
    assert 0.7 < dx.std() / (layouts.START_X_SPREAD / np.sqrt(3)) < 1.3, dx.std()
    assert 0.6 < dz.std() / layouts.START_Z_SIGMA < 1.2, dz.std()
    assert depth.std() > 0.003 and tilt.std() > 0.15
    neck_plus_x = np.cos(lay.bottle_yaw) > 0
    assert 0.3 < neck_plus_x.mean() < 0.7, n


def test_paper_style_grid_draws_every_cell_from_the_training_distribution():
    grid = _np(layouts.eval_grid("id"))
    assert grid.level.shape == (4 * 36,)
    assert (grid.environment == B_ENV).all()
    assert set(grid.level.tolist()) == set(world.ID_LEVELS)
    assert set(grid.cabinet.tolist()) == set(world.ID_CABINETS)
    # 36 X values per level (12 slots in each of the 3 ID cabinets), each at every level.
    assert len(set(np.round(grid.bottle_pos[:, 0], 5).tolist())) == 36
    for k in world.ID_LEVELS:
        assert len(set(np.round(grid.bottle_pos[grid.level == k, 0], 5).tolist())) == 36
    _check_training_distribution(grid)
    # Bottle type and neck direction are drawn independently: all four pairs are common.
    neck = np.cos(grid.bottle_yaw) > 0
    for t in world.ID_BOTTLE_TYPES:
        for d in (False, True):
            assert ((grid.bottle_type == t) & (neck == d)).sum() >= 20, (t, d)
    # What a relative encoding sees (the bottle relative to the carriage, its yaw and type)
    # differs in every cell.
    rel = np.concatenate([grid.bottle_pos - np.stack([grid.rail_start[:, 0], 0 * grid.level,
                                                      grid.rail_start[:, 1]], -1),
                          grid.bottle_yaw[:, None], grid.bottle_type[:, None]], -1)
    assert len(np.unique(np.round(rel, 5), axis=0)) == len(rel)


def test_paper_style_grid_is_seeded():
    a, b, c = (_np(layouts.eval_grid("id", "B", seed)) for seed in (0, 0, 1))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.cabinet, c.cabinet)
    np.testing.assert_array_equal(a.level, c.level)
    np.testing.assert_allclose(a.bottle_pos[:, 0], c.bottle_pos[:, 0], atol=1e-6)  # same X slots
    assert not np.allclose(a.rail_start, c.rail_start)  # other draws


def test_paper_style_grid_ood_factors():
    cells = {"all": 120, "levels": 72, "cabinet": 48, "bottle": 144}
    for ood, n in cells.items():
        g = _np(layouts.eval_grid("ood", ood=ood))
        assert g.level.shape == (n,), ood
        _check_training_distribution(g)
        ood_level = np.isin(g.level, world.OOD_LEVELS)
        ood_cab = g.cabinet == world.OOD_CABINET
        ood_type = np.isin(g.bottle_type, world.OOD_BOTTLE_TYPES)
        if ood == "levels":
            assert ood_level.all() and not ood_cab.any() and not ood_type.any()
        elif ood == "cabinet":
            assert ood_cab.all() and not ood_level.any() and not ood_type.any()
            assert len(set(np.round(g.bottle_pos[:, 0], 5).tolist())) == 12  # unseen X values
        elif ood == "bottle":
            assert ood_type.all() and not ood_cab.any() and not ood_level.any()
        else:
            assert (ood_level ^ ood_cab).all()  # every cell unseen in exactly one of X, Z
            assert set(g.bottle_type.tolist()) == set(range(len(world.BOTTLE_TYPES)))
    with pytest.raises(ValueError, match="environment"):
        layouts.eval_grid("id", None)
    with pytest.raises(ValueError, match="split"):
        layouts.eval_grid("train")
    with pytest.raises(ValueError, match="ood"):
        layouts.eval_grid("ood", ood="x")


def test_eval_layouts_are_training_draws_of_each_factor():
    n = 512
    # In-distribution evaluation layouts are exactly the training sampler's draws.
    lay = _np(layouts.eval_layouts(7, n, "id", "A"))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(np.arange(n))
    ref = _np(jax.vmap(lambda k: layouts.sample(k, "id", "A"))(keys))
    for x, y in zip(lay, ref):  # (jitted vs eager: float rounding may differ in the last bit)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-6)
    _check_training_distribution(lay)
    assert set(lay.level.tolist()) == set(world.ID_LEVELS)
    assert set(lay.cabinet.tolist()) == set(world.ID_CABINETS)
    assert set(lay.bottle_type.tolist()) == set(world.ID_BOTTLE_TYPES)
    # Each OOD factor on its own, and all together.
    for ood in layouts.OOD_FACTORS:
        g = _np(layouts.eval_layouts(0, n, "ood", ood=ood))
        assert (g.environment == B_ENV).all()
        _check_training_distribution(g)
        ood_level = np.isin(g.level, world.OOD_LEVELS)
        ood_cab = g.cabinet == world.OOD_CABINET
        ood_type = np.isin(g.bottle_type, world.OOD_BOTTLE_TYPES)
        if ood == "levels":
            assert ood_level.all() and not ood_cab.any() and not ood_type.any()
            assert set(g.cabinet.tolist()) == set(world.ID_CABINETS)
        elif ood == "cabinet":
            assert ood_cab.all() and not ood_level.any() and not ood_type.any()
            assert set(g.level.tolist()) == set(world.ID_LEVELS)
        elif ood == "bottle":
            assert ood_type.all() and not ood_cab.any() and not ood_level.any()
        else:
            assert (ood_level | ood_cab).all() and ood_level.any() and ood_cab.any()
            assert ood_type.any() and not ood_type.all()
    # Layout i does not depend on n; a key works like a seed; None mixes the environments.
    head = _np(layouts.eval_layouts(jax.random.PRNGKey(7), 8, "id", "A"))
    for x, y in zip(head, lay):
        np.testing.assert_array_equal(x, y[:8])
    assert set(np.asarray(layouts.eval_layouts(0, 64, "id", None).environment).tolist()) == {A, B_ENV}
    with pytest.raises(ValueError, match="ood"):
        layouts.eval_layouts(0, 4, "ood", ood="z")
    with pytest.raises(ValueError, match="n must be"):
        layouts.eval_layouts(0, 0)


def test_offset_sweep_displaces_the_start_of_paired_id_scenes():
    m = 4
    lay, off = layouts.offset_sweep(m)
    lay, off = _np(lay), np.asarray(off)
    cells = len(layouts.SWEEP_DX) * len(layouts.SWEEP_DZ)
    assert off.shape == (cells * m, 2) and lay.level.shape == (cells * m,)
    assert np.abs(off[:, 0]).max() == pytest.approx(0.20) and np.abs(off[:, 1]).max() == pytest.approx(0.08)
    assert {tuple(o) for o in np.round(off.astype(np.float64), 4).tolist()} == {(x, z) for x in layouts.SWEEP_DX for z in layouts.SWEEP_DZ}
    dx, dz, _, _ = _start_offsets(lay)
    np.testing.assert_allclose(dx, off[:, 0], atol=2e-6)
    np.testing.assert_allclose(dz, off[:, 1], atol=2e-6)
    assert set(lay.cabinet.tolist()) <= set(world.ID_CABINETS) and set(lay.level.tolist()) <= set(world.ID_LEVELS)
    assert set(lay.bottle_type.tolist()) <= set(world.ID_BOTTLE_TYPES)
    # Paired: every cell holds the same m scenes, in the same order.
    scene = lambda x: x.reshape(cells, m, *x.shape[1:])  # noqa: E731
    for f in ("cabinet", "level", "bottle_type", "bottle_pos", "bottle_yaw"):
        v = scene(getattr(lay, f))
        assert (v == v[:1]).all(), f
    # Every start is reachable by the rails, even for a larger sweep.
    big, _ = layouts.offset_sweep(64, seed=3)
    rail = np.asarray(big.rail_start)
    assert (rail[:, 0] > mjcf.RAIL_X_RANGE[0]).all() and (rail[:, 0] < mjcf.RAIL_X_RANGE[1]).all()
    assert (rail[:, 1] > mjcf.RAIL_Z_RANGE[0]).all() and (rail[:, 1] < mjcf.RAIL_Z_RANGE[1]).all()
    custom, coff = layouts.offset_sweep(2, dx_values=[0.1], dz_values=[-0.05, 0.0], environment="A")
    np.testing.assert_allclose(np.asarray(coff), [[0.1, -0.05]] * 2 + [[0.1, 0.0]] * 2, atol=1e-7)
    assert (np.asarray(custom.environment) == A).all()
    with pytest.raises(ValueError, match="offset_sweep"):
        layouts.offset_sweep(2, dx_values=[])
