"""The MJCF assets: generated variants agree, contacts are explicit and MJX-supported."""

import pathlib

import mujoco
import numpy as np
import pytest

import sims  # noqa: F401
from sims import mjcf, world

ASSET = pathlib.Path(sims.__file__).parent / "assets" / "bottle_recovery.xml"


def _models():
    return [mujoco.MjModel.from_xml_string(mjcf.build_xml(e, b))
            for e in range(len(world.ENVIRONMENTS)) for b in range(len(world.BOTTLE_TYPES))]


def test_stored_asset_matches_generator():
    assert ASSET.read_text() == mjcf.build_xml(0), "regenerate: sims/assets/bottle_recovery.xml"


def test_variants_share_structure():
    ms = _models()
    for m in ms[1:]:
        assert (m.ngeom, m.nbody, m.njnt, m.nu, m.npair, m.ncam) == (
            ms[0].ngeom, ms[0].nbody, ms[0].njnt, ms[0].nu, ms[0].npair, ms[0].ncam)
        assert [m.geom(i).name for i in range(m.ngeom)] == [ms[0].geom(i).name for i in range(m.ngeom)]
    # A and B differ in shelf positions and rail distance; bottle types in size, colour, mass.
    a, b = ms[0], ms[len(world.BOTTLE_TYPES)]
    assert not np.allclose(a.geom_pos, b.geom_pos)
    bid = mujoco.mj_name2id(a, mujoco.mjtObj.mjOBJ_BODY, "bottle")
    masses = {round(float(m.body_mass[bid]), 4) for m in ms}
    assert len(masses) == len(world.BOTTLE_TYPES)


def test_contacts_are_explicit_pairs_without_cylinders():
    m = _models()[0]
    assert (m.geom_contype == 0).all() and (m.geom_conaffinity == 0).all()
    assert m.npair > 0
    types = m.geom_type
    for g1, g2 in zip(m.pair_geom1, m.pair_geom2):
        pair = {int(types[g1]), int(types[g2])}
        assert int(mujoco.mjtGeom.mjGEOM_CYLINDER) not in pair
        # Collision proxies are hidden from the renderer (group 3).
        assert m.geom_group[g1] == 3 and m.geom_group[g2] == 3
    # Finger pads are boxes; every bottle has a visual cylinder.
    for name in ("pad_left", "pad_right"):
        assert types[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)] == mujoco.mjtGeom.mjGEOM_BOX
    vis = [i for i in range(m.ngeom) if m.geom(i).name.startswith(("standing_", "bottle_body_vis"))]
    assert vis and all(types[i] == mujoco.mjtGeom.mjGEOM_CYLINDER and m.geom_group[i] in (1, 2) for i in vis)


def test_robot_structure():
    m = _models()[0]
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio >= 5
    assert m.opt.iterations <= 10
    slide = mujoco.mjtJoint.mjJNT_SLIDE
    j = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
    assert m.jnt_type[j("rail_x")] == slide and m.jnt_type[j("rail_z")] == slide
    # X spans the three ID cabinets and the OOD cabinet; Z every level's working height.
    lo, hi = m.jnt_range[j("rail_x")]
    assert lo <= world.cabinet_x(1, 0) - world.CABINET_WIDTH / 2
    assert hi >= world.cabinet_x(1, world.OOD_CABINET) + world.SLOT_HALF_SPAN
    from sims import layouts
    zs = [float(layouts.working_rail_z(e, k)) for e in (0, 1) for k in range(world.N_LEVELS)]
    zlo, zhi = m.jnt_range[j("rail_z")]
    assert zlo <= min(zs) - 0.03 and zhi >= max(zs) + 0.03
    assert all(m.jnt_limited[j(f"arm_{i}")] for i in range(1, 8))
    assert {m.sensor(i).name for i in range(m.nsensor)} == {"wrist_force", "wrist_torque"}
    assert {m.camera(i).name for i in range(m.ncam)} == {"head_left", "head_right", "wrist"}


@pytest.mark.parametrize("bad", [dict(environment=2), dict(bottle_type=7)])
def test_build_xml_rejects_bad_variant(bad):
    with pytest.raises(ValueError):
        mjcf.build_xml(**bad)
