"""The ray-cast cameras (sim/render.py) against analytic geometry, MuJoCo's own ray caster and the
spherical reprojections (panovla_jax.spherical)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from panovla_jax import embodiment as E
from panovla_jax import spherical
from panovla_jax.robot import mjcf
from sim.render import (
    CONE_MARGIN,
    CameraSpec,
    Renderer,
    _make_tiles,
    bounding_radius,
    cone_meets_sphere,
    segmentation_classes,
)

# Box room: inner faces at x = ±HX, y = ±HY, floor z = 0 (a plane), ceiling z = HZ (boxes).
HX, HY, HZ = 2.0, 1.5, 2.5
WALL = 0.05  # half thickness of the wall boxes
RIG_POS = np.array([0.3, -0.2, 1.1])
FACES = ("px", "nx", "py", "ny", "ceiling", "floor")  # order of _room_hits' face index
FACE_CLASS = {name: i + 1 for i, name in enumerate(FACES)}
PINHOLE_FOVY = 60.0  # degrees
PIN_H, PIN_W = 24, 32
ERP_H = 64
FISH_S = 96
VIEW_YAW, VIEW_PITCH = 0.6, -0.25  # the "view" camera relative to the rig
YAWS = (0.4, 0.4 + math.pi / 2)  # rig yaws of the two rendered states


def _room_spec() -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.add_material(name="floor", rgba=[0.6, 0.6, 0.6, 1])
    box = mujoco.mjtGeom.mjGEOM_BOX
    walls = {
        "px": ((HX + WALL, 0, HZ / 2), (WALL, HY + 2 * WALL, HZ), (0.9, 0.2, 0.2, 1)),
        "nx": ((-HX - WALL, 0, HZ / 2), (WALL, HY + 2 * WALL, HZ), (0.2, 0.9, 0.2, 1)),
        "py": ((0, HY + WALL, HZ / 2), (HX + 2 * WALL, WALL, HZ), (0.2, 0.2, 0.9, 1)),
        "ny": ((0, -HY - WALL, HZ / 2), (HX + 2 * WALL, WALL, HZ), (0.9, 0.9, 0.2, 1)),
        "ceiling": ((0, 0, HZ + WALL), (HX + 2 * WALL, HY + 2 * WALL, WALL), (0.9, 0.9, 0.9, 1)),
    }
    for name, (pos, half, rgba) in walls.items():
        spec.worldbody.add_geom(
            name=name, type=box, pos=list(pos), size=list(half), rgba=list(rgba)
        )
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1], material="floor"
    )
    rig = spec.worldbody.add_body(name="rig", pos=list(RIG_POS))
    rig.add_joint(name="rig_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    rig.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], mass=0.1, rgba=[0, 0, 0, 0])
    rig.add_camera(name="pano", quat=[1, 0, 0, 0])  # rig frame: x forward, y left, z up
    # A MuJoCo camera looking along rotation_yaw_pitch(VIEW_YAW, VIEW_PITCH) of the rig frame.
    rot = spherical.rotation_yaw_pitch(VIEW_YAW, VIEW_PITCH)
    forward, left, up = rot[:, 0], rot[:, 1], rot[:, 2]
    mat = np.stack([-left, up, -forward], axis=1)  # camera frame: x right, y up, z backward
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    rig.add_camera(name="view", quat=list(quat), fovy=PINHOLE_FOVY)
    # A camera looking along the rig's +x, up = +z (x right = -y).
    rig.add_camera(name="ahead", xyaxes=[0, -1, 0, 0, 0, 1], fovy=PINHOLE_FOVY)
    return spec


def _room_hits(origin, dirs):
    """Analytic distance [...] and face index [...] of rays [..., 3] from inside the room."""
    lo = np.array([-HX, -HY, 0.0])
    hi = np.array([HX, HY, HZ])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(dirs > 0, (hi - origin) / dirs, np.inf)
        t_lo = np.where(dirs < 0, (lo - origin) / dirs, np.inf)
    # Face order: px, nx, py, ny, ceiling (z hi), floor (z lo).
    t = np.stack(
        [t_hi[..., 0], t_lo[..., 0], t_hi[..., 1], t_lo[..., 1], t_hi[..., 2], t_lo[..., 2]], -1
    )
    order = np.sort(t, axis=-1)
    return order[..., 0], np.argmin(t, axis=-1), order[..., 1] - order[..., 0]


def _rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _mujoco_pinhole_dirs(h, w, fovy_deg):
    """Camera-frame (MuJoCo: x right, y up, looking along -z) unit rays, row 0 at the top."""
    focal = (h / 2) / math.tan(math.radians(fovy_deg) / 2)
    u = np.arange(w) + 0.5 - w / 2
    v = np.arange(h) + 0.5 - h / 2
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu, -vv, -np.full_like(uu, focal)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def room():
    """The room rendered at both rig yaws, by one jitted render_batch."""
    model = _room_spec().compile()
    cams = [
        CameraSpec("pano", "erp", ERP_H, 2 * ERP_H),
        CameraSpec("fisheye", "dual_fisheye", FISH_S, FISH_S, frame="pano"),
        CameraSpec("view", "pinhole", PIN_H, PIN_W),
        CameraSpec("ahead", "pinhole", PIN_H, PIN_W),
    ]
    renderer = Renderer(model, cams, geom_class=segmentation_classes(model, FACE_CLASS))
    datas = []
    for yaw in YAWS:
        data = mujoco.MjData(model)
        data.qpos[model.joint("rig_yaw").qposadr[0]] = yaw
        mujoco.mj_forward(model, data)
        datas.append(mjx.put_data(model, data))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *datas)
    out = jax.tree.map(np.asarray, jax.jit(renderer.render_batch)(batch))
    return model, renderer, out


def _env(out, i):
    return jax.tree.map(lambda x: x[i], out)


def test_output_shapes_and_dtypes(room):
    _, _, out = room
    expected = {
        "pano": (2, ERP_H, 2 * ERP_H),
        "fisheye": (2, 2, FISH_S, FISH_S),
        "view": (2, PIN_H, PIN_W),
        "ahead": (2, PIN_H, PIN_W),
    }
    for name, shape in expected.items():
        assert out[name]["rgb"].shape == shape + (3,) and out[name]["rgb"].dtype == np.uint8
        assert out[name]["depth"].shape == shape and out[name]["depth"].dtype == np.float32
        assert out[name]["seg"].shape == shape and out[name]["seg"].dtype == np.int32


@pytest.mark.parametrize("env", [0, 1])
def test_erp_depth_and_seg_match_the_room(room, env):
    _, _, out = room
    dirs = spherical.erp_rays(ERP_H, 2 * ERP_H) @ _rz(YAWS[env]).T  # rig -> world
    t, face, gap = _room_hits(RIG_POS, dirs)
    erp = _env(out, env)["pano"]
    np.testing.assert_allclose(erp["depth"], t, rtol=1e-4, atol=1e-4)
    clear = gap > 1e-3  # away from the room's edges, where two faces tie
    np.testing.assert_array_equal(erp["seg"][clear], face[clear] + 1)
    assert np.all(erp["seg"] > 0)


def test_pinhole_depth_matches_the_room(room):
    """'ahead' looks along the rig's +x: every pixel's depth and face from MuJoCo's convention."""
    _, _, out = room
    cam_dirs = _mujoco_pinhole_dirs(PIN_H, PIN_W, PINHOLE_FOVY)
    cam_to_rig = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]])  # columns: cam x, y, z in rig
    for env, yaw in enumerate(YAWS):
        world = cam_dirs @ (_rz(yaw) @ cam_to_rig).T
        t, face, gap = _room_hits(RIG_POS, world)
        img = _env(out, env)["ahead"]
        np.testing.assert_allclose(img["depth"], t, rtol=1e-4, atol=1e-4)
        clear = gap > 1e-3
        np.testing.assert_array_equal(img["seg"][clear], face[clear] + 1)
    # At yaw 0.4 the optical axis meets the +x wall: the centre of the image sees it.
    centre = _env(out, 0)["ahead"]["seg"][PIN_H // 2, PIN_W // 2]
    assert centre == FACE_CLASS["px"]
    # The camera is turned 0.4 rad left of +x: its left columns see the left (+y) wall, its
    # right columns do not.
    seg = _env(out, 0)["ahead"]["seg"]
    assert FACE_CLASS["py"] in seg[:, 0] and FACE_CLASS["py"] not in seg[:, -1]


def test_erp_turns_with_the_rig(room):
    """Yawing the rig left by 90° shifts the ERP right by a quarter of its width."""
    _, _, out = room
    a, b = _env(out, 0)["pano"], _env(out, 1)["pano"]
    shift = (2 * ERP_H) // 4
    np.testing.assert_allclose(b["depth"], np.roll(a["depth"], shift, axis=1), rtol=1e-4)
    same = b["seg"] == np.roll(a["seg"], shift, axis=1)
    assert same.mean() > 0.99


def test_dual_fisheye_reprojects_to_the_direct_erp(room):
    _, _, out = room
    for env in range(2):
        images = _env(out, env)
        fish, erp = images["fisheye"], images["pano"]
        outside = ~spherical.seam_band_mask(ERP_H, 2 * ERP_H)
        depth = spherical.dual_fisheye_to_erp(fish["depth"][..., None], ERP_H, 2 * ERP_H)[..., 0]
        rel = np.abs(depth - erp["depth"]) / erp["depth"]
        assert np.quantile(rel[outside], 0.95) < 0.02
        rgb = spherical.dual_fisheye_to_erp(fish["rgb"], ERP_H, 2 * ERP_H)
        close = np.all(np.abs(rgb - erp["rgb"].astype(np.float32)) <= 12, axis=-1)
        assert close[outside].mean() > 0.9
        # Lens 0 looks forward: its centre pixel sees the rig's +x direction.
        centre_dir = _rz(YAWS[env]) @ np.array([1.0, 0.0, 0.0])
        t, _, _ = _room_hits(RIG_POS, centre_dir)
        c = FISH_S // 2
        ring = fish["depth"][0, c - 1 : c + 1, c - 1 : c + 1]
        np.testing.assert_allclose(ring.mean(), t, rtol=0.02)
        # Outside the image circles: nothing.
        assert fish["seg"][0, 0, 0] == 0 and fish["depth"][1, -1, -1] == 0.0


def test_perspective_cut_from_erp_matches_pinhole(room):
    """spherical.erp_to_perspective of the ERP agrees with the 'view' camera's own render."""
    _, _, out = room
    fov_x = 2 * math.atan(math.tan(math.radians(PINHOLE_FOVY) / 2) * PIN_W / PIN_H)
    for env in range(2):
        images = _env(out, env)
        erp, view = images["pano"], images["view"]
        depth = spherical.erp_to_perspective(
            erp["depth"][..., None], VIEW_YAW, VIEW_PITCH, fov_x, PIN_H, PIN_W
        )[..., 0]
        rel = np.abs(depth - view["depth"]) / view["depth"]
        assert np.quantile(rel, 0.95) < 0.03
        rgb = spherical.erp_to_perspective(erp["rgb"], VIEW_YAW, VIEW_PITCH, fov_x, PIN_H, PIN_W)
        close = np.all(np.abs(rgb - view["rgb"].astype(np.float32)) <= 12, axis=-1)
        inner = close[2:-2, 2:-2]
        assert inner.mean() > 0.85


# --------------------------------------------------------------------------------------------
# Every primitive against MuJoCo's ray caster


def _primitive_model():
    spec = mujoco.MjSpec()
    spec.add_material(name="m", rgba=[0.5, 0.6, 0.7, 1])
    G = mujoco.mjtGeom
    rng = np.random.default_rng(0)
    shapes = [
        (G.mjGEOM_SPHERE, [0.3, 0, 0]),
        (G.mjGEOM_CAPSULE, [0.15, 0.4, 0]),
        (G.mjGEOM_ELLIPSOID, [0.4, 0.2, 0.3]),
        (G.mjGEOM_CYLINDER, [0.25, 0.3, 0]),
        (G.mjGEOM_BOX, [0.3, 0.2, 0.4]),
        (G.mjGEOM_BOX, [0.1, 0.5, 0.1]),
        (G.mjGEOM_CAPSULE, [0.1, 0.2, 0]),
    ]
    for i, (gtype, size) in enumerate(shapes):
        angle = 2 * math.pi * i / len(shapes)
        pos = [2.0 * math.cos(angle), 2.0 * math.sin(angle), 0.8 + 0.3 * rng.standard_normal()]
        quat = rng.standard_normal(4)
        spec.worldbody.add_geom(
            name=f"g{i}",
            type=gtype,
            size=size,
            pos=pos,
            quat=list(quat / np.linalg.norm(quat)),
            material="m",
        )
    spec.worldbody.add_geom(name="ground", type=G.mjGEOM_PLANE, size=[3, 3, 1], material="m")
    spec.worldbody.add_camera(name="probe")
    return spec.compile()


def test_primitives_match_mujoco_ray():
    model = _primitive_model()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    origin = np.array([0.1, -0.2, 0.9])
    rng = np.random.default_rng(1)
    dirs = rng.standard_normal((3000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ref_t = np.empty(len(dirs))
    ref_g = np.empty(len(dirs), dtype=np.int64)
    gid = np.zeros(1, dtype=np.int32)
    for i, d in enumerate(dirs):
        ref_t[i] = mujoco.mj_ray(model, data, origin, d, None, 1, -1, gid)
        ref_g[i] = gid[0]
    r = Renderer(model, [CameraSpec("probe", "pinhole", 2, 2)])
    t, slot = jax.jit(r.cast)(
        jnp.asarray(origin, jnp.float32),
        jnp.asarray(dirs, jnp.float32),
        jnp.asarray(data.geom_xpos[r.geom_ids], jnp.float32),
        jnp.asarray(data.geom_xmat.reshape(-1, 3, 3)[r.geom_ids], jnp.float32),
    )
    t, geom = np.asarray(t), r.geom_ids[np.asarray(slot)]
    hit = ref_g >= 0
    assert hit.mean() > 0.3 and (~hit).mean() > 0.1  # the sample sees both hits and misses
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], ref_t[hit], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(geom[hit], ref_g[hit])
    hit_types = {int(x) for x in model.geom_type[np.unique(ref_g[hit])]}
    assert hit_types == {int(x) for x in model.geom_type}  # every primitive type was hit


# --------------------------------------------------------------------------------------------
# The robot's cameras


@pytest.mark.timeout(120)
def test_robot_cameras_batched():
    """All four robot cameras render in a batch; rigs and views follow the base."""
    model = mjcf.robot_model()
    size = 16
    cams = [CameraSpec(name, "pinhole", size, size) for name in E.LOCAL_CAMERAS]
    cams += [
        CameraSpec(E.PANO_CAMERA, "erp", size, 2 * size),
        CameraSpec("pano_fisheye", "dual_fisheye", size, size, frame=E.PANO_CAMERA),
    ]
    renderer = Renderer(model, cams)
    datas, mj = [], []
    for base_x in (0.0, 0.5):
        data = mujoco.MjData(model)
        data.qpos[:] = mjcf.home_qpos(model)
        data.qpos[model.joint("base_x").qposadr[0]] = base_x
        mujoco.mj_forward(model, data)
        mj.append(data)
        datas.append(mjx.put_data(model, data))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *datas)
    out = jax.tree.map(np.asarray, jax.jit(renderer.render_batch)(batch))
    assert out["pano_fisheye"]["rgb"].shape == (2, 2, size, size, 3)
    for name in E.LOCAL_CAMERAS + (E.PANO_CAMERA,):
        assert out[name]["rgb"].shape[:1] == (2,)
    # The robot has no walls around it: the ERP's upper half (sky) is empty, the floor is below.
    pano = out[E.PANO_CAMERA]
    assert np.all(pano["seg"][:, : size // 2 - 1] == 0)
    assert np.all(pano["seg"][:, size // 2 + 2 :] > 0)  # the 5 m floor ends near the horizon
    # Default classes are geom id + 1. Every pixel of every local view agrees with mj_ray cast
    # along the same pixel ray (MuJoCo camera convention).
    cam_dirs = _mujoco_pinhole_dirs(size, size, mjcf.FRONT_CAMERA_FOVY).reshape(-1, 3)
    assert mjcf.WRIST_CAMERA_FOVY == mjcf.FRONT_CAMERA_FOVY
    gid = np.zeros(1, dtype=np.int32)
    for env, data in enumerate(mj):
        for name in E.LOCAL_CAMERAS:
            world = cam_dirs @ data.cam(name).xmat.reshape(3, 3).T
            ref, ids = [], []
            for d in world:
                ref.append(mujoco.mj_ray(model, data, data.cam(name).xpos, d, None, 1, -1, gid))
                ids.append(gid[0])
            ref = np.array(ref)
            seg = out[name]["seg"][env].reshape(-1)
            depth = out[name]["depth"][env].reshape(-1)
            same = seg == np.array(ids) + 1
            assert same.mean() > 0.97, name
            np.testing.assert_allclose(depth[same & (seg > 0)], ref[same & (seg > 0)], rtol=1e-3)
    # The wrist cameras see their own fingers at home (open gripper below the view centre).
    for arm, name in zip(E.ARMS, E.WRIST_CAMERAS):
        pads = {model.geom(f"{j}_pad").id + 1 for j in E.finger_joint_names(arm)}
        assert pads <= set(np.unique(out[name]["seg"][0])), name


def test_bad_inputs_are_reported():
    model = mjcf.robot_model()
    with pytest.raises(ValueError, match="kind"):
        CameraSpec("front", "orthographic", 8, 8)
    with pytest.raises(ValueError, match="square"):
        CameraSpec("pano", "dual_fisheye", 8, 16)
    with pytest.raises(ValueError, match="no camera named 'nope'"):
        Renderer(model, [CameraSpec("nope", "pinhole", 8, 8)])
    with pytest.raises(ValueError, match="no body named"):
        Renderer(model, [CameraSpec("front", "pinhole", 8, 8)], exclude_bodies=["ghost"])
    with pytest.raises(ValueError, match="geom_class"):
        Renderer(model, [CameraSpec("front", "pinhole", 8, 8)], geom_class=np.zeros(3))
    spec = mujoco.MjSpec()
    spec.add_material(name="m")
    spec.add_mesh(name="tet", uservert=[0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1])
    spec.worldbody.add_geom(name="blob", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="tet")
    spec.worldbody.add_camera(name="c")
    with pytest.raises(ValueError, match="blob"):
        Renderer(spec.compile(), [CameraSpec("c", "pinhole", 4, 4)])


def test_fisheye_pano_source_agrees_with_the_direct_erp_away_from_the_seam():
    """The robot's camera path in a task scene: two equidistant 200° fisheye lenses rendered,
    stitched by spherical.dual_fisheye_to_erp. Outside the seam band the stitched rgb has a
    PSNR of at least 24 dB against the direct ERP (measured 31.0 dB at H = 48, 34.8 dB at H = 128:
    the difference is resampling blur at edges) and >= 95% of the pixels carry the same class
    (measured 98.2%)."""
    from sim.env import FISHEYE_CAMERA, MujocoEnv, make_renderer

    env = MujocoEnv("move_pen")
    env.reset(2)
    h = 48
    args = (env.model, env.sim.geom_class, 8, h, ("front",))
    direct = make_renderer(*args)
    stitched = make_renderer(*args, pano_source="fisheye", keep_fisheye=True)
    assert stitched.size == math.ceil(h * 200 / 180)
    data = mjx.put_data(env.model, env.data)
    a = jax.tree.map(np.asarray, jax.jit(direct.render)(data))[E.PANO_CAMERA]
    out = jax.tree.map(np.asarray, jax.jit(stitched.render)(data))
    b = out[E.PANO_CAMERA]
    assert out[FISHEYE_CAMERA]["rgb"].shape == (2, stitched.size, stitched.size, 3)
    for key in ("rgb", "depth", "seg"):
        assert b[key].shape == a[key].shape and b[key].dtype == a[key].dtype, key
    outside = ~spherical.seam_band_mask(h, 2 * h)
    err = (b["rgb"].astype(np.float64) - a["rgb"])[outside]
    psnr = 10 * np.log10(255.0**2 / np.mean(err**2))
    assert psnr >= 24.0, psnr
    assert (b["seg"] == a["seg"])[outside].mean() >= 0.95
    with pytest.raises(ValueError, match="pano_source"):
        make_renderer(*args, pano_source="cubemap")


# --------------------------------------------------------------------------------------------
# Tile culling: Renderer(tile=N) against the full cast


def test_cone_meets_sphere():
    """Behind the cone: never a candidate; the camera inside a sphere: always; and no sphere
    that a ray of the cone hits is ever culled (brute force over sampled rays)."""
    axis = jnp.asarray([[1.0, 0.0, 0.0]])
    half = jnp.asarray([0.1])
    apex = jnp.asarray([0.5, -0.2, 1.0])
    cases = {  # centre offset from the apex, radius, candidate
        "ahead": ((5.0, 0.3, 0.0), 0.1, True),
        "behind": ((-5.0, 0.0, 0.0), 1.0, False),
        "just behind": ((-0.3, 0.0, 0.0), 0.25, False),
        "camera inside": ((-0.3, 0.0, 0.0), 0.5, True),
        "beside, out of the cone": ((5.0, 1.0, 0.0), 0.1, False),  # 0.197 rad > 0.1 + 0.0196
        "beside, grazing the cone": ((5.0, 1.0, 0.0), 0.5, True),  # 0.197 rad < 0.1 + 0.0995
    }
    offsets = jnp.asarray([c[0] for c in cases.values()], jnp.float32)
    radii = jnp.asarray([c[1] for c in cases.values()], jnp.float32)
    got = np.asarray(cone_meets_sphere(axis, half, apex, apex + offsets, radii))[0]
    for (name, (_, _, expected)), value in zip(cases.items(), got, strict=True):
        assert value == expected, name

    rng = np.random.default_rng(0)
    num_cones, num_spheres, num_rays = 8, 200, 400
    axes = rng.standard_normal((num_cones, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    halves = rng.uniform(0.02, 0.3, num_cones)
    centres = rng.uniform(-3, 3, (num_spheres, 3))
    spheres_r = rng.uniform(0.05, 0.6, num_spheres)
    cand = np.asarray(
        cone_meets_sphere(
            jnp.asarray(axes, jnp.float32),
            jnp.asarray(halves, jnp.float32),
            jnp.zeros(3),
            jnp.asarray(centres, jnp.float32),
            jnp.asarray(spheres_r, jnp.float32),
        )
    )
    for c in range(num_cones):
        # Rays uniform in the cone's solid angle, its rim included.
        cos_theta = rng.uniform(np.cos(halves[c]), 1.0, num_rays)
        cos_theta[:40] = np.cos(halves[c])
        phi = rng.uniform(0, 2 * np.pi, num_rays)
        u = np.cross(axes[c], [0.0, 0.0, 1.0] if abs(axes[c, 2]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(axes[c], u)
        sin_theta = np.sqrt(1 - cos_theta**2)
        rays = cos_theta[:, None] * axes[c] + sin_theta[:, None] * (
            np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
        )
        along = rays @ centres.T  # [rays, spheres]: the closest approach along each ray
        closest = np.linalg.norm(centres, axis=1) ** 2 - np.maximum(along, 0.0) ** 2
        hit = np.any(closest <= spheres_r**2, axis=0)
        assert np.all(cand[c][hit]), c
        assert (~cand[c]).sum() > num_spheres // 2  # and it does cull


def test_tiles_cover_the_image_and_bound_their_rays():
    """Tiles of an image whose sides are no multiple of N: every pixel in exactly one tile
    entry (the overhang repeats edge pixels), and every ray inside its tile's cone."""
    erp = spherical.erp_rays(13, 26).reshape(-1, 3)
    fisheye = spherical.dual_fisheye_rays(5)[0].reshape(-1, 3)
    for rays, shape, tile in ((erp, (13, 26), 4), (erp, (13, 26), 1), (fisheye, (2, 5, 5), 2)):
        tiles = _make_tiles(rays, shape, tile)
        np.testing.assert_array_equal(
            tiles.index.reshape(-1)[tiles.position], np.arange(math.prod(shape))
        )
        members = rays[tiles.index]  # [T, P, 3]
        across = np.linalg.norm(np.cross(tiles.axis[:, None, :], members), axis=-1)
        angle = np.arctan2(across, np.einsum("ti,tpi->tp", tiles.axis, members))
        assert np.all(angle <= tiles.half_angle[:, None] - CONE_MARGIN + 1e-6)
    tiles = _make_tiles(np.zeros((4 * 6, 3)), (4, 6), 2)
    assert tiles.index.shape == (2 * 3, 4)
    np.testing.assert_array_equal(tiles.index[0], [0, 1, 6, 7])  # neighbouring pixels


def test_bounding_radius():
    types = [int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE)]
    types += [int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)]
    types += [int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_PLANE)]
    size = np.array(
        [[0.3, 0, 0], [0.1, 0.4, 0], [0.3, 0.4, 0], [0.1, 0.5, 0.2], [1, 2, 2], [1, 1, 1]]
    )
    np.testing.assert_allclose(
        bounding_radius(np.array(types), size), [0.3, 0.5, 0.5, 0.5, 3.0, np.inf], rtol=1e-6
    )


@pytest.fixture(scope="module")
def pen_states():
    """move_pen states as one batch: a reset, and resets with the arms off home (N(0, 0.4 rad)
    per joint) and the base moved, so robot geoms come close to the cameras."""
    from sim.env import MujocoEnv

    env = MujocoEnv("move_pen")
    model, data = env.model, env.data
    rng = np.random.default_rng(0)
    datas = []
    for i in range(4):
        env.reset(i)
        if i:
            for name in E.ARM_JOINTS:
                data.qpos[model.joint(name).qposadr[0]] += 0.4 * rng.standard_normal()
            for name, scale in zip(E.BASE_JOINTS, (0.2, 0.2, 0.5), strict=True):
                data.qpos[model.joint(name).qposadr[0]] += scale * rng.standard_normal()
            mujoco.mj_forward(model, data)
        datas.append(mjx.put_data(model, data))
    return model, env.sim.geom_class, jax.tree.map(lambda *x: jnp.stack(x), *datas)


# (cameras, tile, K): K covers every tile's candidates of these states (candidate_counts: at
# most 9 boxes and 8 capsules per tile), below the scene's 19 boxes and 10 capsules, so those
# types go through the culled cast. The second set has no side divisible by its tile.
CULLED_SETS = {
    "divisible": (
        [
            CameraSpec("front", "pinhole", 24, 32),
            CameraSpec(E.PANO_CAMERA, "erp", 16, 32),
        ],
        2,
        9,
    ),
    "ragged": (
        [
            CameraSpec("right_wrist", "pinhole", 20, 31),
            CameraSpec("fisheye", "dual_fisheye", 22, 22, frame=E.PANO_CAMERA),
        ],
        3,
        9,
    ),
}


def _same_images(a, b):
    """rgb and seg equal; depth equal up to float32 rounding (1e-6 relative; misses, depth 0,
    exactly). The culled cast runs the full cast's arithmetic on each (ray, geom) pair, but XLA
    may compile it differently in another program. With XLA's default flags the images came out
    bitwise equal (these sets, and bench_sim --tile at 224² + 256 x 512); under this suite's flags
    (conftest.py: backend optimisation level 0) up to 154 of 3,072 depths of a camera differed
    by one or two ulps (<= 2.3e-7 relative), rgb and seg still equal."""
    for cam in b:
        np.testing.assert_array_equal(a[cam]["rgb"], b[cam]["rgb"], err_msg=f"{cam} rgb")
        np.testing.assert_array_equal(a[cam]["seg"], b[cam]["seg"], err_msg=f"{cam} seg")
        np.testing.assert_array_equal(a[cam]["depth"] == 0, b[cam]["depth"] == 0, err_msg=cam)
        np.testing.assert_allclose(a[cam]["depth"], b[cam]["depth"], rtol=1e-6, atol=0)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(CULLED_SETS))
def test_tile_culled_render_equals_the_full_render(pen_states, name):
    """Moved arms and base, pinhole, ERP and dual-fisheye cameras: the same images
    (:func:`_same_images`)."""
    model, geom_class, batch = pen_states
    cams, tile, k = CULLED_SETS[name]
    full = Renderer(model, cams, geom_class=geom_class)
    culled = Renderer(model, cams, geom_class=geom_class, tile=tile, max_candidates=k)
    expected = jax.tree.map(np.asarray, jax.jit(full.render_batch)(batch))
    images, overflow = jax.jit(culled.render_batch_with_stats)(batch)
    assert not bool(overflow)  # so these are the culled cast's images, not the fallback's
    _same_images(jax.tree.map(np.asarray, images), expected)
    for cam in cams:
        assert np.any(expected[cam.name]["seg"] > 0), cam.name
    # It does cull: most tiles test far fewer geoms than the scene has.
    counts = jax.tree.map(np.asarray, jax.jit(jax.vmap(culled.candidate_counts))(batch))
    for cam in cams:
        assert counts[cam.name]["box"].max() <= k and counts[cam.name]["box"].mean() < 4


@pytest.mark.timeout(120)
def test_tile_overflow_falls_back_to_the_full_cast(pen_states):
    """max_candidates=1 and no spill tiles: tiles overflow, it is reported, and the images are
    still exact (for the batch, and for one state through render's own cond)."""
    model, geom_class, batch = pen_states
    cams = [CameraSpec("front", "pinhole", 12, 16)]
    full = Renderer(model, cams, geom_class=geom_class)
    culled = Renderer(model, cams, geom_class=geom_class, tile=4, max_candidates=1, spill_tiles=0)
    expected = jax.tree.map(np.asarray, jax.jit(full.render_batch)(batch))
    counts = jax.jit(jax.vmap(culled.candidate_counts))(batch)
    assert int(counts["front"]["box"].max()) > 1  # a real overflow
    images, overflow = jax.jit(culled.render_batch_with_stats)(batch)
    assert bool(overflow)
    _same_images(jax.tree.map(np.asarray, images), expected)
    one = jax.jit(culled.render)(jax.tree.map(lambda x: x[1], batch))
    _same_images(jax.tree.map(np.asarray, one), jax.tree.map(lambda x: x[1], expected))
    with pytest.raises(ValueError, match="tile"):
        full.candidate_counts(jax.tree.map(lambda x: x[0], batch))
    with pytest.raises(ValueError, match="max_candidates"):
        Renderer(model, cams, tile=4, max_candidates=0)
    with pytest.raises(ValueError, match="spill_tiles"):
        Renderer(model, cams, tile=4, spill_tiles=-1)


@pytest.mark.timeout(120)
def test_overflowing_tiles_are_cast_in_full_in_place(pen_states):
    """K = 2 leaves many tiles with more candidates. With enough spill tiles they are cast
    against every geom of their type in place: no whole-batch fallback, the same images. With
    fewer spill tiles than overflowing tiles the batch falls back, and is still exact."""
    model, geom_class, batch = pen_states
    cams = [CameraSpec("front", "pinhole", 24, 32), CameraSpec(E.PANO_CAMERA, "erp", 16, 32)]
    full = Renderer(model, cams, geom_class=geom_class)
    expected = jax.tree.map(np.asarray, jax.jit(full.render_batch)(batch))
    roomy = Renderer(model, cams, geom_class=geom_class, tile=4, max_candidates=2, spill_tiles=32)
    counts = jax.tree.map(np.asarray, jax.jit(jax.vmap(roomy.candidate_counts))(batch))
    over = {c.name: (counts[c.name]["box"] > 2).sum(axis=1) for c in cams}  # [envs] per camera
    assert all(o.max() > 1 for o in over.values()), over  # several tiles overflow per camera
    assert all(o.max() <= 32 for o in over.values()), over
    images, overflow = jax.jit(roomy.render_batch_with_stats)(batch)
    assert not bool(overflow)
    _same_images(jax.tree.map(np.asarray, images), expected)
    tight = Renderer(model, cams, geom_class=geom_class, tile=4, max_candidates=2, spill_tiles=1)
    images, overflow = jax.jit(tight.render_batch_with_stats)(batch)
    assert bool(overflow)
    _same_images(jax.tree.map(np.asarray, images), expected)
