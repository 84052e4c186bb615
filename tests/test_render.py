"""sims.render against independent expectations: pinhole projection, analytic depths and
silhouettes computed in numpy from MuJoCo's (CPU) camera poses, occlusion, group filtering,
per-world model changes under vmap, and culling equal to the exhaustive render."""

import functools

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sims import render

H, W = 45, 61  # odd and non-square: the centre pixel's ray is the optical axis
PARK = (40.0, -40.0, -5.0)  # below the floor, out of every camera's view

XML = f"""
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="teal" rgba="0 0.6 0.6 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" rgba="0.8 0.8 0.8 1"/>
    <camera name="front" pos="0 -2 0.5" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <camera name="down" pos="0.3 0.2 2.0" fovy="60"/>
    <camera name="tilted" pos="1.2 -1.6 1.1" xyaxes="0.8 0.6 0 -0.25 0.33 0.91" fovy="50"/>
    <body name="ball" mocap="true" pos="{' '.join(map(str, PARK))}">
      <geom name="ball" type="sphere" size="0.2" rgba="1 0 0 1"/></body>
    <body name="cyl" mocap="true" pos="{' '.join(map(str, PARK))}">
      <geom name="cyl" type="cylinder" size="0.1 0.3" rgba="0 0 1 1"/></body>
    <body name="cap" mocap="true" pos="{' '.join(map(str, PARK))}">
      <geom name="cap" type="capsule" size="0.08 0.2" rgba="1 1 0 1"/></body>
    <body name="wall" mocap="true" pos="{' '.join(map(str, PARK))}">
      <geom name="wall" type="box" size="0.6 0.05 0.6" rgba="0 1 0 1"/></body>
    <body name="ghost" mocap="true" pos="{' '.join(map(str, PARK))}">
      <geom name="ghost" type="box" size="0.5 0.05 0.5" rgba="1 0 1 1" group="3"/></body>
    <body name="egg" mocap="true" pos="{' '.join(map(str, PARK))}">
      <geom name="egg" type="ellipsoid" size="0.1 0.2 0.3" material="teal"/></body>
    <body name="dof" pos="{' '.join(map(str, PARK))}"><joint type="hinge"/>
      <geom type="sphere" size="0.01" group="4"/></body>
  </worldbody>
</mujoco>
"""
BODIES = ("ball", "cyl", "cap", "wall", "ghost", "egg")
CAMS = ("front", "down", "tilted")


@pytest.fixture(scope="module")
def world():
    mj_model = mujoco.MjModel.from_xml_string(XML)
    mx = mjx.put_model(mj_model)
    cams = tuple(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in CAMS)
    gid = {b: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, b) for b in BODIES}
    scene = render.make_scene(mj_model)

    @jax.jit
    def forward(mocap_pos):
        return mjx.forward(mx, mjx.make_data(mx).replace(mocap_pos=mocap_pos))

    @functools.partial(jax.jit, static_argnames=("scene", "height", "width"))
    def draw(model, data, scene=scene, height=H, width=W):
        return render.render_cameras(scene, model, data, cams, height, width, return_depth=True)

    draw3 = jax.jit(jax.vmap(draw, in_axes=(None, 0)))  # the one compile most tests share

    def shoot(*cases):
        """Render up to 3 worlds (mocap_pos each) with the shared compiled batch of 3."""
        cases = list(cases) + [cases[-1]] * (3 - len(cases))
        imgs, depth = draw3(mx, jax.vmap(forward)(jnp.stack(cases)))
        return np.asarray(imgs), np.asarray(depth)

    return dict(mj=mj_model, mx=mx, cams=cams, gid=gid, scene=scene, forward=forward, draw=draw,
                draw3=draw3, shoot=shoot)


def mocap(world, **placed):
    """mocap_pos with the named bodies at the given points and the rest parked."""
    pos = np.tile(np.asarray(PARK, np.float32), (len(BODIES), 1))
    for name, p in placed.items():
        pos[BODIES.index(name)] = p
    return jnp.asarray(pos)


def cpu_camera(world, mocap_pos, cam):
    """Camera pose from MuJoCo's own CPU forward kinematics (independent of MJX)."""
    d = mujoco.MjData(world["mj"])
    d.mocap_pos[:] = np.asarray(mocap_pos)
    mujoco.mj_forward(world["mj"], d)
    c = world["cams"][CAMS.index(cam)]
    return d.cam_xpos[c].astype(np.float64), d.cam_xmat[c].reshape(3, 3).astype(np.float64)


def pixel_rays(world, cam, height=H, width=W):
    """World-frame rays (H, W, 3) with camera z-component -1, through the pixel centres."""
    fovy = float(world["mj"].cam_fovy[world["cams"][CAMS.index(cam)]])
    t = np.tan(np.deg2rad(fovy) / 2)
    u = ((2 * np.arange(width) + 1) / width - 1) * t * width / height
    v = (1 - (2 * np.arange(height) + 1) / height) * t
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, -np.ones_like(uu)], -1), t


def project(point, cam_pos, cam_mat, fovy_deg, height=H, width=W):
    """(row, col) in pixel units (pixel centres at integers) of a world point, pinhole model."""
    x, y, z = cam_mat.T @ (np.asarray(point, np.float64) - cam_pos)
    t = np.tan(np.deg2rad(fovy_deg) / 2)
    u, v = x / -z, y / -z
    col = (u / (t * width / height) + 1) * width / 2 - 0.5
    row = (1 - v / t) * height / 2 - 0.5
    return row, col


def is_color(img, rgb):
    """Pixels whose hue matches a saturated primary/secondary colour (shading scales it)."""
    img = img.astype(np.int32)
    on = np.asarray(rgb) > 0
    hi = img[..., on].min(-1) if on.any() else 0
    lo = img[..., ~on].max(-1) if (~on).any() else np.zeros(img.shape[:2], np.int32)
    return (hi > 40) & (hi > lo + 40)


def test_shapes_and_dtypes(world):
    imgs, depth = world["shoot"](mocap(world))
    assert imgs.shape == (3, 3, H, W, 3) and imgs.dtype == np.uint8  # (world, cam, H, W, 3)
    assert depth.shape == (3, 3, H, W) and depth.dtype == np.float32
    # 32 x 32 through the low-level call, on a one-sphere scene (cheap to compile).
    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="sphere" size="1"/>'
                                       "</worldbody></mujoco>")
    scene = render.make_scene(m)
    eye = np.eye(3, dtype=np.float32)
    img = render.render(scene, np.zeros((1, 3)), eye[None], m.geom_size, m.geom_rgba,
                        np.array([0, 0, 3.0]), eye, 45.0, 32, 32)
    assert img.shape == (32, 32, 3) and img.dtype == jnp.uint8
    assert (np.asarray(img)[16, 16] != np.asarray(img)[0, 0]).any()  # sphere vs background


def test_sphere_appears_where_projection_says(world):
    cam_pos, cam_mat = cpu_camera(world, mocap(world), "tilted")
    fovy = float(world["mj"].cam_fovy[world["cams"][2]])
    # Points 1.5 m in front of the camera at different image positions.
    offsets = [(0.0, 0.0), (0.3, 0.15), (-0.3, -0.2)]
    points = [cam_pos + cam_mat @ np.array([dx, dy, -1.5]) for dx, dy in offsets]
    imgs, _ = world["shoot"](*[mocap(world, ball=p) for p in points])
    for k, p in enumerate(points):
        row, col = project(p, cam_pos, cam_mat, fovy)
        red = is_color(imgs[k, 2], (1, 0, 0))
        assert red[int(round(row)), int(round(col))], (k, row, col)
        rr, cc = np.nonzero(red)
        # The sphere's silhouette is an ellipse centred (to ~0.1 px here) on the projected centre.
        assert abs(rr.mean() - row) < 0.6 and abs(cc.mean() - col) < 0.6, (k, rr.mean(), cc.mean(), row, col)


def test_depth_of_plane_and_sphere(world):
    pos = mocap(world, ball=(0.0, 0.0, 0.5))
    img, depth = world["shoot"](pos)
    img, depth = img[0], depth[0]
    # Looking straight down from 2 m: the floor is at z-depth 2 in every pixel the ball misses.
    ball = is_color(np.asarray(img[1]), (1, 0, 0))
    assert ball.sum() > 20
    np.testing.assert_allclose(depth[1][~ball], 2.0, rtol=1e-5)
    # Tilted camera: the floor's z-depth along each pixel ray (camera-z component -1) is the
    # ray parameter where it reaches z = 0.
    cam_pos, cam_mat = cpu_camera(world, pos, "tilted")
    rays, _ = pixel_rays(world, "tilted")
    dz = (rays @ cam_mat.T)[..., 2]
    t_floor = np.where(dz < 0, cam_pos[2] / -np.where(dz < 0, dz, -1), np.inf)
    red = is_color(np.asarray(img[2]), (1, 0, 0))
    floor = np.isfinite(t_floor) & ~red
    np.testing.assert_allclose(depth[2][floor], t_floor[floor], rtol=2e-5)
    assert np.all(np.isinf(depth[2][~np.isfinite(t_floor)]))  # sky: no hit
    # Front camera on the ball's axis, 2 m away: the centre pixel hits at 2 - r; every ball
    # pixel matches the analytic ray-sphere root.
    centre = depth[0][H // 2, W // 2]
    np.testing.assert_allclose(centre, 2.0 - 0.2, rtol=1e-5)
    cam_pos, cam_mat = cpu_camera(world, pos, "front")
    rays, _ = pixel_rays(world, "front")
    dw = rays @ cam_mat.T
    oc = cam_pos - np.array([0.0, 0.0, 0.5])
    a, b, c = (dw * dw).sum(-1), (dw * oc).sum(-1), oc @ oc - 0.2**2
    disc = b * b - a * c
    hit = disc > 1e-9
    t_ball = (-b - np.sqrt(np.where(hit, disc, 0))) / a
    front_ball = is_color(np.asarray(img[0]), (1, 0, 0))
    assert np.array_equal(front_ball, hit) or np.sum(front_ball != hit) <= 4  # rim pixels
    both = front_ball & hit
    np.testing.assert_allclose(depth[0][both], t_ball[both], rtol=1e-4)


def test_silhouette_width_matches_projected_diameter(world):
    dist = 1.2
    imgs, _ = world["shoot"](mocap(world, cyl=(0.0, -2.0 + dist, 0.5)),
                             mocap(world, cap=(0.0, -2.0 + dist, 0.5)))
    cam_pos, cam_mat = cpu_camera(world, mocap(world), "front")
    fovy = float(world["mj"].cam_fovy[world["cams"][0]])
    _, tan_half = pixel_rays(world, "front")
    for k, (rgb, radius, top) in enumerate([((0, 0, 1), 0.1, 0.3), ((1, 1, 0), 0.08, 0.28)]):
        mask = is_color(imgs[k, 0], rgb)
        # Vertical cylinder seen side-on: its silhouette spans u = +-r / sqrt(D^2 - r^2).
        expected = 2 * radius / np.sqrt(dist**2 - radius**2) * W / (2 * tan_half * W / H)
        width = mask[H // 2].sum()
        assert abs(width - expected) <= 1.0, (k, width, expected)
        # Top: the cylinder's near rim (flat end seen from below its top) / the capsule's cap.
        near = dist - radius if k == 0 else dist
        row_top, _ = project((0.0, -2.0 + near, 0.5 + top), cam_pos, cam_mat, fovy)
        assert 3 < row_top and abs(np.nonzero(mask.any(1))[0].min() - row_top) <= 1.0, (k, row_top)


def test_nearer_geom_wins(world):
    # A red ball in front of a green wall, then the wall in front of the ball.
    imgs, depth = world["shoot"](mocap(world, ball=(0, -1.0, 0.5), wall=(0, -0.5, 0.5)),
                                 mocap(world, ball=(0, -0.2, 0.5), wall=(0, -0.9, 0.5)))
    centre = (H // 2, W // 2)
    assert is_color(np.asarray(imgs[0, 0]), (1, 0, 0))[centre]
    assert is_color(np.asarray(imgs[1, 0]), (0, 1, 0))[centre]
    np.testing.assert_allclose(depth[0, 0][centre], 1.0 - 0.2, rtol=1e-5)
    np.testing.assert_allclose(depth[1, 0][centre], 1.1 - 0.05, rtol=1e-5)
    # Beside the ball (u = 0.26 > r / sqrt(D^2 - r^2) = 0.20), the wall shows.
    assert is_color(imgs[0, 0], (0, 1, 0))[centre[0], W // 2 + 14]


def test_group_three_is_hidden(world):
    pos = mocap(world, ghost=(0, -1.0, 0.5))
    imgs, _ = world["shoot"](pos)
    assert not is_color(imgs[0, 0], (1, 0, 1)).any()
    d = world["forward"](pos)
    everything = render.make_scene(world["mj"], groups=(0, 1, 2, 3))
    img3, depth3 = world["draw"](world["mx"], d, scene=everything)
    assert is_color(np.asarray(img3[0]), (1, 0, 1))[H // 2, W // 2]
    np.testing.assert_allclose(depth3[0][H // 2, W // 2], 1.0 - 0.05, rtol=1e-5)


def test_per_world_size_and_colour_under_vmap(world):
    g = world["gid"]["ball"]
    d = world["forward"](mocap(world, ball=(0, -1.0, 0.5)))
    radii = jnp.array([0.05, 0.1, 0.2])
    colours = jnp.array([[1, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 1]], jnp.float32)

    def one(r, c):
        m = world["mx"]
        m = m.replace(geom_size=m.geom_size.at[g, 0].set(r), geom_rgba=m.geom_rgba.at[g].set(c))
        return world["draw"](m, d)

    imgs, _ = jax.jit(jax.vmap(one))(radii, colours)
    _, tan_half = pixel_rays(world, "front")
    for k in range(3):
        mask = is_color(np.asarray(imgs[k, 0]), np.asarray(colours[k, :3]))
        r = float(radii[k])
        expected = 2 * r / np.sqrt(1.0 - r * r) * W / (2 * tan_half * W / H)
        assert abs(mask[H // 2].sum() - expected) <= 1.0, (k, mask[H // 2].sum(), expected)


def assert_same_render(img_a, depth_a, img_b, depth_b):
    """Two renders of one world by separately compiled programs (batched and single) agree:
    bit for bit at XLA's default CPU optimisation; at the test suite's -O0 (conftest) a depth may
    differ by float rounding, which can flip a pixel of the floor's checker or a ray grazing the
    floor's horizon. So: where the depths are equal the colours are too (a pixel's colour is a
    function of what its ray hit); elsewhere the depths differ by rounding only, or both are
    beyond 1e6 m (a grazing ray that hit the plane far away or just missed it)."""
    same = depth_a == depth_b
    np.testing.assert_array_equal(img_a[same], img_b[same])
    finite = np.isfinite(depth_a) & np.isfinite(depth_b)
    np.testing.assert_allclose(depth_a[finite & ~same], depth_b[finite & ~same], rtol=1e-5)
    one_missed = np.isfinite(depth_a) != np.isfinite(depth_b)
    assert np.all(np.fmin(depth_a, depth_b)[one_missed] > 1e6)


def test_vmap_and_jit_equal_single_world_renders(world):
    cases = [mocap(world, ball=(0.2, -1.0, 0.6), cyl=(-0.3, -0.8, 0.3)),
             mocap(world, cap=(0.1, 0.2, 0.3), egg=(0.5, 0.0, 0.4)),
             mocap(world, wall=(0.0, -0.4, 0.5), ball=(0.3, 0.3, 0.3))]
    data = jax.vmap(world["forward"])(jnp.stack(cases))
    batched, bdepth = world["draw3"](world["mx"], data)
    for k in range(3):
        dk = jax.tree_util.tree_map(lambda x: x[k], data)
        single, sdepth = world["draw"](world["mx"], dk)
        assert_same_render(np.asarray(batched[k]), np.asarray(bdepth[k]), np.asarray(single),
                           np.asarray(sdepth))
    # Without jit (op by op) too, for one camera through the low-level call.
    dk = jax.tree_util.tree_map(lambda x: x[0], data)
    c = world["cams"][2]
    eager = render.render(world["scene"], dk.geom_xpos, dk.geom_xmat, world["mx"].geom_size,
                          render._effective_rgba(world["scene"], world["mx"]), dk.cam_xpos[c],
                          dk.cam_xmat[c], world["mx"].cam_fovy[c], H, W)
    assert np.mean(np.asarray(eager) != np.asarray(batched[0, 2])) < 1e-3


def test_material_colour_when_rgba_is_default(world):
    imgs, _ = world["shoot"](mocap(world, egg=(0.0, -1.0, 0.5)))
    r, g, b = imgs[0, 0][H // 2, W // 2].astype(int)
    assert g - r > 60 and abs(g - b) <= 2  # teal (0, .6, .6), shaded (+ a white highlight)


def test_lambert_shading_of_a_face_towards_the_camera(world):
    # Front camera on the green wall's face (normal -y = towards the camera): the centre pixel
    # is rgb * (ambient + headlight + key * max(n.L, 0)) + the headlight highlight (n.h = 1).
    imgs, _ = world["shoot"](mocap(world, wall=(0, -1.0, 0.5)), mocap(world, ball=(0, -1.0, 0.5)))
    key = np.asarray(render.KEY_LIGHT_DIR) / np.linalg.norm(render.KEY_LIGHT_DIR)
    light = render.AMBIENT + render.HEADLIGHT + render.KEY_LIGHT * max(-key[1], 0.0)
    expected = np.clip(np.round(255 * (np.array([0, 1, 0]) * light + render.SPECULAR)), 0, 255)
    np.testing.assert_array_equal(imgs[0, 0][H // 2, W // 2], expected)
    # A sphere is brightest where it faces the camera and darker towards its rim.
    red = imgs[1, 0][..., 0].astype(int)
    assert red[H // 2, W // 2] > red[H // 2, W // 2 + 5] + 20


SHELF_XML = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom type="plane" size="0 0 1" rgba=".7 .7 .7 1"/>
    <camera name="c" pos="0.05 -0.45 0.42" xyaxes="1 0 0 0 0.2 1" fovy="70"/>
    {boards}{bottles}
    <body pos="0.1 0 0.33" euler="0 90 30"><freejoint/>
      <geom type="cylinder" size="0.03 0.08" rgba=".9 .1 .1 1"/></body>
  </worldbody>
</mujoco>
"""


def test_tile_culling_equals_exhaustive_render():
    boards = "".join(f'<geom type="box" pos="0 0.15 {z}" size="0.5 0.15 0.01" rgba=".6 .5 .4 1"/>'
                     for z in (0.28, 0.55))
    bottles = "".join(
        f'<geom type="cylinder" pos="{-0.45 + 0.09 * i} {0.1 + 0.1 * (i % 2)} {z + 0.1}" '
        f'size="0.03 0.09" rgba="{0.1 + 0.08 * i % 0.9:.2f} .5 .8 1"/>'
        for z in (0.28, 0.55) for i in range(10))
    mj_model = mujoco.MjModel.from_xml_string(SHELF_XML.format(boards=boards, bottles=bottles))
    d = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, d)  # the low-level call takes poses from anywhere
    exact = render.make_scene(mj_model, budget={k: 10**6 for k in render.TYPES})
    size = (48, 64)
    args = (d.geom_xpos, d.geom_xmat, mj_model.geom_size, mj_model.geom_rgba, d.cam_xpos[0],
            d.cam_xmat[0], mj_model.cam_fovy[0]) + size
    load = render.tile_load(exact, *args)
    need = int(load["cylinder"].max())
    assert 2 <= need < len(exact.of("cylinder"))  # culling has work to do here
    # Budget = the worst tile's load: the selection runs (top_k) and must lose nothing.
    culled = render.make_scene(mj_model, budget={"cylinder": need, "box": 2})
    assert culled.budget[render.TYPES.index("cylinder")] == need
    img_exact = np.asarray(jax.jit(lambda: render.render(exact, *args))())
    img_culled = np.asarray(jax.jit(lambda: render.render(culled, *args))())
    np.testing.assert_array_equal(img_culled, img_exact)
    # A smaller budget may only change tiles whose load exceeds it.
    small = render.make_scene(mj_model, budget={"cylinder": need - 1, "box": 2})
    img_small = np.asarray(jax.jit(lambda: render.render(small, *args))())
    t = small.tile
    changed = (img_small != img_exact).any(-1)
    over = np.asarray(load["cylinder"]) > need - 1
    over_px = np.repeat(np.repeat(over, t, 0), t, 1)[: size[0], : size[1]]
    assert not (changed & ~over_px).any()


def test_make_scene_rejects_meshes_in_drawn_groups():
    xml = """<mujoco><asset><mesh name="m" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
      <worldbody><geom name="hull" type="mesh" mesh="m"/>
      <geom name="proxy" type="mesh" mesh="m" group="3"/></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(ValueError, match="hull"):
        render.make_scene(m)
    assert render.make_scene(m, groups=(1, 2)).num_rendered == 0


def test_save_png_round_trip(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (3, 20, 30, 3), dtype=np.uint8)
    path = tmp_path / "cams.png"
    render.save_png(path, imgs)
    back = np.asarray(Image.open(path))
    np.testing.assert_array_equal(back, render.tile_images(imgs))
    assert back.shape == (20, 3 * 30 + 2 * 2, 3)
    np.testing.assert_array_equal(back[:, 32:62], imgs[1])
    assert [p.name for p in tmp_path.iterdir()] == ["cams.png"]  # no temp file left behind
