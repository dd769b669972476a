"""Batched, jittable cameras from the MJX state: a ray caster over the model's primitive geoms.

Every pixel casts one ray from its camera's centre; rays are intersected analytically with every
visible geom (plane, sphere, capsule, ellipsoid, cylinder, box), the nearest hit wins, and the
pixel gets simple Lambertian shading of the geom's colour, the distance along the ray and the
geom's segmentation class. Per camera and geom type, the (ray, geom) work is a few fused
element-wise operations (ray direction into the geom's frame — the camera centre is shared, so
its local coordinates are per geom — and the analytic hit test) followed by one variadic
min-reduction over the geoms, so nothing of size [rays, geoms] need be stored: this suits the
GPU. Only the hit geom's normal is computed, for
shading (``mjx.ray`` returns none; ``experiments/bench_sim.py --compare-mjx-ray`` times both).

Tile culling (``Renderer(..., tile=N)``): testing every ray against every geom wastes most of the
work, since a geom covers a small part of each image. Each camera's pixels are grouped into
N × N tiles; a tile's rays lie inside a cone from the camera centre (precomputed axis and
half-angle in the pose frame), and a geom whose bounding sphere misses that cone cannot be hit
by any of them. Per tile and geom type, the first K candidates in slot order are gathered and
only they are tested, with the same arithmetic as the full cast, so every (ray, geom) t is the
same and ties break the same way: the images equal the full render's. (XLA may still compile
that arithmetic differently in the two programs: with its default flags they came out bitwise
equal; at backend optimisation level 0, as the tests run, some depths differed by an ulp or two.)
A tile with more than K candidates of a type is an overflow. The first F overflowing tiles of a
camera and type (``spill_tiles``) are cast against every geom of that type in place, which
costs F × N² rays; only when more tiles overflow does the batched render fall back to the full
cast. (At batch 1024 some tile always overflowed at K = 8, so a whole-batch fallback alone
left culling 3× slower than the full cast on an H200.)

Outputs per camera (pure functions of the data; ``jax.vmap`` over envs, or use
:meth:`Renderer.render_batch`):

- ``rgb``   uint8 [h, w, 3]; background (no hit) is black.
- ``depth`` float32 [h, w]: metres along the ray from the camera centre (not the z-buffer
  distance); 0 where the ray hits nothing.
- ``seg``   int32 [h, w]: the hit geom's class id; 0 (background) where nothing is hit.

Dual-fisheye cameras give [2, S, S, ...] (lens 0 forward, lens 1 backward); pixels outside a
lens's image circle are black with depth 0 and class 0.

Camera kinds and frames:

- ``pinhole``: a MuJoCo camera (looks along its frame's -z, +y up, +x right); row 0 is the top
  of the image. ``fovy`` is the vertical field of view in DEGREES (MuJoCo's convention);
  pixels are square.
- ``erp`` and ``dual_fisheye``: a panorama rig whose frame is given by the camera (or site)
  named ``frame`` (default: ``name``; the robot's rig is ``pano``). The rig frame's axes are
  x forward, y left, z up, so a rig-frame ray r points along ``xmat @ r`` in the world. Rays
  come from ``panovla_jax.spherical`` (``erp_rays``, ``dual_fisheye_rays``); for dual fisheye
  ``fovy`` is each lens's field of view in degrees (default 200).

The robot's camera path: on the robot the panorama comes from a dual-fisheye camera through
``spherical.dual_fisheye_to_erp``. :class:`FisheyePano` reproduces it: the top rig is rendered
as two equidistant fisheye lenses (r = f·θ, image circle radius S/2 at θ = fov/2; fov 200° by
default, so the lenses overlap 10° each side of the seam plane; lens 0 forward, lens 1
backward), and the ERP rgb is their reprojection with the seam blend, exactly the robot's
function. Depth and segmentation take the nearest pixel of the lens of larger weight (ids and
depth edges must not be blended). S defaults to matching the ERP's angular resolution:
S = ceil(H · fov / π). Outside the seam band the stitched rgb agrees with the direct ERP to
within the resampling blur (``tests/test_sim_render.py`` states the PSNR it holds).

Einsum letters: p pixels (rays), g geoms, i/j 3-D components, t tiles.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from panovla_jax import spherical

KINDS = ("pinhole", "erp", "dual_fisheye")
DEFAULT_FISHEYE_FOV_DEG = math.degrees(spherical.DEFAULT_FISHEYE_FOV)
# Direction the light travels (world frame): from above, slightly from the front-left.
DEFAULT_LIGHT_DIR = (-0.35, -0.25, -0.9)
AMBIENT = 0.3  # shade of a surface facing away from the light
DIFFUSE = 0.5  # Lambertian term of the fixed light
HEADLIGHT = 0.2  # Lambertian term of a light at the camera, so shapes read from every side
MUJOCO_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)  # a geom rgba left at this value shows its material

_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = (
    int(mujoco.mjtGeom.mjGEOM_PLANE),
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX),
)
_SUPPORTED = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)
_EPS = 1e-6  # m; hits closer than this to the origin are ignored
# rad added to every tile cone's half-angle: it covers the float32 rounding of the rays, the cone
# axis and the angles of the cull test (each ~1e-6 rad), so no geom a ray hits is ever culled.
CONE_MARGIN = 1e-3
_TYPE_NAMES = {t: mujoco.mjtGeom(t).name.removeprefix("mjGEOM_").lower() for t in _SUPPORTED}


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """One rendered camera."""

    name: str  # output key; also the MuJoCo camera (or rig camera/site) unless ``frame`` is set
    kind: str  # "pinhole" | "erp" | "dual_fisheye"
    height: int  # image rows (dual_fisheye: the square lens image side S)
    width: int  # image columns (erp: usually 2 * height; dual_fisheye: must equal height)
    fovy: float | None = None  # degrees: pinhole vertical fov (None: the model camera's fovy);
    # dual_fisheye: each lens's fov (None: 200); ignored for erp
    frame: str | None = None  # camera or site whose pose is used (None: ``name``), e.g. "pano"

    @property
    def pose_name(self) -> str:
        return self.name if self.frame is None else self.frame

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(
                f"camera {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}"
            )
        if self.height < 1 or self.width < 1:
            raise ValueError(
                f"camera {self.name!r}: height and width must be >= 1, got "
                f"{self.height} x {self.width}"
            )
        if self.kind == "dual_fisheye" and self.height != self.width:
            raise ValueError(
                f"camera {self.name!r}: dual_fisheye lens images are square, got "
                f"{self.height} x {self.width}"
            )
        if self.fovy is not None and not 0.0 < self.fovy < 360.0:
            raise ValueError(f"camera {self.name!r}: fovy must be in (0, 360) degrees")


def segmentation_classes(
    mj_model: mujoco.MjModel, mapping: Mapping[str, int] | None = None, *, default: int = 0
) -> np.ndarray:
    """Class id of every geom, [ngeom] int32.

    Without ``mapping``, geom g gets class g + 1 (instance ids; 0 stays background). With it,
    a geom takes the class of its own name, else of its name's prefix before the first ".",
    else of its body's name, else ``default``.
    """
    if mapping is None:
        return np.arange(1, mj_model.ngeom + 1, dtype=np.int32)
    out = np.full(mj_model.ngeom, default, dtype=np.int32)
    for g in range(mj_model.ngeom):
        name = mj_model.geom(g).name
        body = mj_model.body(mj_model.geom_bodyid[g]).name
        for key in (name, name.split(".", 1)[0], body):
            if key and key in mapping:
                out[g] = mapping[key]
                break
    return out


@dataclasses.dataclass(frozen=True)
class _Tiles:
    """A camera's rays grouped into T tiles of P = N² neighbouring pixels, and each tile's cone."""

    index: np.ndarray  # [T, P] int32: the camera's ray (row of _Camera.rays) at each tile entry;
    # tiles past an image edge repeat the edge pixels
    position: np.ndarray  # [p] int32: each ray's entry in the flattened [T * P] tiles
    axis: np.ndarray  # [T, 3] float32 unit cone axes, pose frame
    half_angle: np.ndarray  # [T] float32 radians: the widest ray from the axis, + CONE_MARGIN


@dataclasses.dataclass(frozen=True)
class _Camera:
    spec: CameraSpec
    obj: str  # "camera" or "site": where the pose is read from
    index: int  # camera / site id
    rays: np.ndarray  # [p, 3] unit directions in the pose frame (MuJoCo camera or rig frame)
    valid: np.ndarray | None  # [p] bool (dual fisheye image circles), None: all valid
    shape: tuple[int, ...]  # output image shape without channels
    tiles: _Tiles | None = None  # set when the renderer culls per tile


class Renderer:
    """Ray-cast renderer of a fixed set of cameras of one MuJoCo model.

    Args:
      mj_model: the model the MJX data comes from (geom tables are taken from it once).
      cameras: what to render; looked up by name in the model.
      geom_class: [ngeom] class id per geom for ``seg`` (default :func:`segmentation_classes`:
        geom id + 1).
      exclude_bodies: names of bodies whose geoms are not drawn (e.g. a camera housing).
      geom_groups: MuJoCo geom groups that are drawn (MuJoCo's viewer shows 0, 1, 2).
      light_dir: direction in which the fixed light travels, world frame.
      tile: None casts every ray against every drawn geom. N culls per N × N pixel tile (see
        the module docstring): a ray is tested only against the geoms whose bounding sphere
        meets its tile's cone of rays, which is most of the cast's work saved when geoms are
        small in the image. The images are the same either way (see the module docstring).
      max_candidates: K, the most geoms of one type tested per tile when culling: the culled
        cast's work is [rays, K] per type, so K bounds it. Types with at most K geoms, and
        planes (infinite or room-sized: in nearly every cone), are tested in full. A tile with
        more than K candidates of a type overflows. :meth:`candidate_counts` helps choose K.
      spill_tiles: F, the overflowing tiles per camera and type that are cast against every
        geom of the type in place: F × N² × geoms of the type tests, paid whether or not F
        tiles overflow, so keep F a few percent of a camera's tiles. Only when more than F
        tiles of some camera and type overflow does :meth:`render_batch` render the whole
        batch with the full cast (exact, at the full cast's cost), and
        :meth:`render_batch_with_stats` says so. 0: any overflow does.

    Geoms that are fully transparent (alpha 0) or in other groups are skipped. Visible geoms of
    unsupported types (mesh, height field, SDF) raise a ValueError naming them.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        cameras: Sequence[CameraSpec],
        *,
        geom_class: np.ndarray | None = None,
        exclude_bodies: Sequence[str] = (),
        geom_groups: Sequence[int] = (0, 1, 2),
        light_dir: Sequence[float] = DEFAULT_LIGHT_DIR,
        tile: int | None = None,
        max_candidates: int = 16,
        spill_tiles: int = 32,
    ):
        if not cameras:
            raise ValueError("Renderer needs at least one CameraSpec")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        if tile is not None and tile < 1:
            raise ValueError(f"tile must be None or >= 1, got {tile}")
        if max_candidates < 1:
            raise ValueError(f"max_candidates must be >= 1, got {max_candidates}")
        if spill_tiles < 0:
            raise ValueError(f"spill_tiles must be >= 0, got {spill_tiles}")
        self.tile = tile
        self.max_candidates = int(max_candidates)
        self.spill_tiles = int(spill_tiles)
        self.cameras = tuple(cameras)
        self._cams = tuple(self._camera(mj_model, c) for c in cameras)
        if tile is not None:
            self._cams = tuple(
                dataclasses.replace(c, tiles=_make_tiles(c.rays, c.shape, tile)) for c in self._cams
            )
        if geom_class is None:
            geom_class = segmentation_classes(mj_model)
        geom_class = np.asarray(geom_class)
        if geom_class.shape != (mj_model.ngeom,):
            raise ValueError(
                f"geom_class must have shape [ngeom] = [{mj_model.ngeom}], got {geom_class.shape}"
            )
        excluded = set()
        for body in exclude_bodies:
            bid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, body)
            if bid < 0:
                raise ValueError(f"exclude_bodies: no body named {body!r} in the model")
            excluded.add(bid)

        rgba = np.array(mj_model.geom_rgba, dtype=np.float32)
        matid = np.asarray(mj_model.geom_matid)
        use_mat = (matid >= 0) & np.all(np.isclose(rgba, MUJOCO_DEFAULT_RGBA), axis=1)
        rgba[use_mat] = np.asarray(mj_model.mat_rgba)[matid[use_mat]]
        visible = [
            g
            for g in range(mj_model.ngeom)
            if rgba[g, 3] > 0
            and int(mj_model.geom_group[g]) in set(geom_groups)
            and int(mj_model.geom_bodyid[g]) not in excluded
        ]
        bad = [
            mj_model.geom(g).name or f"#{g}"
            for g in visible
            if mj_model.geom_type[g] not in _SUPPORTED
        ]
        if bad:
            raise ValueError(
                f"Renderer draws primitive geoms only; these visible geoms are not primitives: "
                f"{bad} (exclude their bodies or move them to a hidden group)"
            )
        self.geom_ids = np.array(visible, dtype=np.int32)  # [g] model geom ids that are drawn
        self.num_geoms = len(visible)
        gtype = np.asarray(mj_model.geom_type)[self.geom_ids]
        # Per type: positions (within the drawn geoms) of the geoms of that type, static.
        self._by_type = {t: np.nonzero(gtype == t)[0] for t in _SUPPORTED if np.any(gtype == t)}
        self._gtype = jnp.asarray(gtype, jnp.int32)
        size = np.asarray(mj_model.geom_size)[self.geom_ids]
        self._size = jnp.asarray(size, jnp.float32)
        self._radius = bounding_radius(gtype, size)  # [g] float32, static
        self._albedo = jnp.asarray(rgba[self.geom_ids, :3], jnp.float32)
        self._class = jnp.asarray(geom_class[self.geom_ids], jnp.int32)
        light = -np.asarray(light_dir, dtype=np.float64)
        self._to_light = jnp.asarray(light / np.linalg.norm(light), jnp.float32)

    # ----------------------------------------------------------------------------------------
    # Setup

    @staticmethod
    def _camera(mj_model, spec: CameraSpec) -> _Camera:
        cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, spec.pose_name)
        site_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, spec.pose_name)
        if spec.kind == "pinhole":
            if cam_id < 0:
                raise ValueError(
                    f"pinhole camera {spec.name!r}: no camera named {spec.pose_name!r} in the model"
                )
            fovy = float(mj_model.cam_fovy[cam_id]) if spec.fovy is None else float(spec.fovy)
            fov_x = 2.0 * math.atan(math.tan(math.radians(fovy) / 2.0) * spec.width / spec.height)
            # spherical's camera frame (x forward, y left, z up) -> MuJoCo's (-z forward, -x
            # left, +y up): (f, l, u) -> (-l, u, -f).
            fwd_left_up = spherical.pinhole_rays(spec.height, spec.width, fov_x)
            rays = np.stack([-fwd_left_up[..., 1], fwd_left_up[..., 2], -fwd_left_up[..., 0]], -1)
            return _Camera(spec, "camera", cam_id, _flat(rays), None, (spec.height, spec.width))
        if cam_id >= 0:
            obj, index = "camera", cam_id
        elif site_id >= 0:
            obj, index = "site", site_id
        else:
            raise ValueError(
                f"{spec.kind} camera {spec.name!r}: no camera or site named {spec.pose_name!r}"
            )
        if spec.kind == "erp":
            rays = spherical.erp_rays(spec.height, spec.width)
            return _Camera(spec, obj, index, _flat(rays), None, (spec.height, spec.width))
        fov = math.radians(DEFAULT_FISHEYE_FOV_DEG if spec.fovy is None else spec.fovy)
        rays, valid = spherical.dual_fisheye_rays(spec.height, fov)  # [2, S, S, 3], [S, S]
        valid = np.broadcast_to(valid, rays.shape[:3])
        return _Camera(
            spec, obj, index, _flat(rays), valid.reshape(-1), (2, spec.height, spec.width)
        )

    # ----------------------------------------------------------------------------------------
    # Rendering

    def render(self, data) -> dict[str, dict[str, jax.Array]]:
        """Images of every camera for one state (an ``mjx.Data``, or ``mujoco.MjData``).

        Returns {camera name: {"rgb": uint8 [..., 3], "depth": float32 [...], "seg": int32 [...]}}
        with [...] = [h, w] (pinhole, erp) or [2, S, S] (dual_fisheye). Pure and jittable.
        With ``tile``, an overflow falls back to the full cast through ``lax.cond``; under
        ``jax.vmap`` that cond becomes a select that runs both casts, so batch with
        :meth:`render_batch`, which decides once for the whole batch.
        """
        if self.tile is None:
            return self._render(data, cull=False)[0]
        images, overflow = self._render(data, cull=True)
        return jax.lax.cond(overflow, lambda: self._render(data, cull=False)[0], lambda: images)

    def render_batch(self, data) -> dict[str, dict[str, jax.Array]]:
        """:meth:`render` vmapped over a leading env axis of batched MJX data (jit it outside)."""
        return self.render_batch_with_stats(data)[0]

    def render_batch_with_stats(self, data) -> tuple[dict[str, dict[str, jax.Array]], jax.Array]:
        """(:meth:`render_batch`'s images, overflow: bool [] scalar) of batched MJX data.

        With ``tile``, the culled cast renders the batch; if more than ``spill_tiles`` tiles
        of one camera and type had more than ``max_candidates`` candidates, in any env
        (``overflow``), the batch is rendered again with the full cast instead. The cond is on
        one scalar outside the vmap, so only one branch runs. Without ``tile``, overflow is
        always False.
        """
        if self.tile is None:
            return jax.vmap(lambda d: self._render(d, cull=False)[0])(data), jnp.bool_(False)
        images, overflow = jax.vmap(lambda d: self._render(d, cull=True))(data)
        overflow = jnp.any(overflow)

        def full():
            return jax.vmap(lambda d: self._render(d, cull=False)[0])(data)

        return jax.lax.cond(overflow, full, lambda: images), overflow

    def candidate_counts(self, data) -> dict[str, dict[str, jax.Array]]:
        """Candidate geoms per tile of one state: {camera: {type name: int32 [T]}} (needs
        ``tile``; every non-plane type, culled or not). For choosing ``max_candidates``."""
        if self.tile is None:
            raise ValueError("candidate_counts needs a Renderer built with tile=N")
        geom_xpos, _ = self._geom_poses(data)
        out = {}
        for cam in self._cams:
            pos, mat = self._pose(data, cam)
            cand = self._tile_candidates(cam.tiles, pos, mat, geom_xpos)
            out[cam.spec.name] = {
                _TYPE_NAMES[t]: jnp.sum(cand[:, slots], axis=1, dtype=jnp.int32)
                for t, slots in self._by_type.items()
                if t != _PLANE
            }
        return out

    def _geom_poses(self, data):
        """(geom_xpos [g, 3], geom_xmat [g, 3, 3]) of the drawn geoms."""
        geom_xpos = jnp.asarray(data.geom_xpos, jnp.float32)[self.geom_ids]
        geom_xmat = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)[self.geom_ids]
        return geom_xpos, geom_xmat

    @staticmethod
    def _pose(data, cam: _Camera):
        """(centre [3], rotation [3, 3] pose frame -> world) of a camera."""
        if cam.obj == "camera":
            pos = jnp.asarray(data.cam_xpos, jnp.float32)[cam.index]
            mat = jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3)[cam.index]
        else:
            pos = jnp.asarray(data.site_xpos, jnp.float32)[cam.index]
            mat = jnp.asarray(data.site_xmat, jnp.float32).reshape(-1, 3, 3)[cam.index]
        return pos, mat

    def _render(self, data, *, cull: bool):
        """(images as :meth:`render`, overflow bool []) of one state, culled or full cast."""
        geom_xpos, geom_xmat = self._geom_poses(data)
        # Each camera's rays share its centre, so each camera gets its own cast (the geoms'
        # local origins are then per geom, not per ray); shading runs once over all rays.
        origins, dirs, ts, slots = [], [], [], []
        overflow = jnp.bool_(False)
        for cam in self._cams:
            pos, mat = self._pose(data, cam)
            cam_dirs = jnp.asarray(cam.rays) @ mat.T  # [p_cam, 3] world
            if cull:
                t, slot, over = self._cast_tiles(cam, pos, mat, cam_dirs, geom_xpos, geom_xmat)
                overflow = overflow | over
            else:
                t, slot = self.cast(pos, cam_dirs, geom_xpos, geom_xmat)
            dirs.append(cam_dirs)
            origins.append(jnp.broadcast_to(pos, cam.rays.shape))
            ts.append(t)
            slots.append(slot)
        rgb, depth, seg = self._shade(
            jnp.concatenate(origins),
            jnp.concatenate(dirs),
            jnp.concatenate(ts),
            jnp.concatenate(slots),
            geom_xpos,
            geom_xmat,
        )
        out = {}
        start = 0
        for cam in self._cams:
            stop = start + cam.rays.shape[0]
            c_rgb, c_depth, c_seg = rgb[start:stop], depth[start:stop], seg[start:stop]
            if cam.valid is not None:
                valid = jnp.asarray(cam.valid)
                c_rgb = jnp.where(valid[:, None], c_rgb, 0)
                c_depth = jnp.where(valid, c_depth, 0.0)
                c_seg = jnp.where(valid, c_seg, 0)
            out[cam.spec.name] = {
                "rgb": c_rgb.reshape(cam.shape + (3,)),
                "depth": c_depth.reshape(cam.shape),
                "seg": c_seg.reshape(cam.shape),
            }
            start = stop
        return out, overflow

    def cast(self, origins, dirs, geom_xpos, geom_xmat):
        """Nearest hit of each ray: (t [p] metres, inf on a miss; slot [p] int32).

        origins [p, 3] (or [3], shared), dirs [p, 3] unit, world frame; geom_xpos [g, 3] and
        geom_xmat [g, 3, 3] of the drawn geoms (``geom_ids``), which ``slot`` indexes (its value
        on a miss is meaningless).
        """
        best_t = jnp.full(dirs.shape[:1], jnp.inf, jnp.float32)
        best_slot = jnp.zeros(dirs.shape[:1], jnp.int32)
        for gtype, slots in self._by_type.items():
            t_min, slot = self._cast_type(gtype, slots, origins, dirs, geom_xpos, geom_xmat)
            closer = t_min < best_t
            best_t = jnp.where(closer, t_min, best_t)
            best_slot = jnp.where(closer, slot, best_slot)
        return best_t, best_slot

    def _cast_type(self, gtype, slots, origins, dirs, geom_xpos, geom_xmat):
        """Nearest hit among the geoms of one type (positions ``slots`` [gt] in the drawn geoms):
        (t [p], slot [p]); the other arguments as :meth:`cast`."""
        slots_j = jnp.asarray(slots, jnp.int32)
        mat = geom_xmat[slots_j]  # [gt, 3, 3]
        centre = jnp.einsum("gji,gj->gi", mat, geom_xpos[slots_j])  # R^T x, [gt, 3]
        if origins.ndim == 1:  # one origin: its local coordinates are per geom, [1, gt]
            o_local = jnp.einsum("gji,j->gi", mat, origins) - centre
            o = [o_local[None, :, i] for i in range(3)]
        else:
            o = [c - centre[None, :, i] for i, c in enumerate(_to_local(origins, mat))]
        d = _to_local(dirs, mat)
        t = _INTERSECT[gtype](o, d, self._size[slots_j].T[:, None, :])
        t_min, k = _min_and_index(t)
        return t_min, slots_j[k]

    def _tile_candidates(self, tiles: _Tiles, pos, mat, geom_xpos):
        """[T, g] bool: drawn geom g's bounding sphere meets tile T's cone (camera at pos)."""
        axis = jnp.asarray(tiles.axis) @ mat.T  # [T, 3] world
        return cone_meets_sphere(
            axis, jnp.asarray(tiles.half_angle), pos, geom_xpos, jnp.asarray(self._radius)
        )

    def _cast_tiles(self, cam: _Camera, pos, mat, cam_dirs, geom_xpos, geom_xmat):
        """:meth:`cast` of one camera's rays (shared origin pos [3], cam_dirs [p, 3] world),
        tile-culled: (t [p], slot [p], overflow bool []).

        Per type, the same per-geom quantities as :meth:`cast` (frame, local origin, size) are
        gathered for each tile's candidates, so each (ray, geom) t is computed by the same
        float32 arithmetic; candidates keep ascending slot order, so the min-reduction breaks
        ties as :meth:`cast` does, and types combine in the same order with the same strict <.
        """
        tiles = cam.tiles
        num_tiles, per_tile = tiles.index.shape
        tile_dirs = cam_dirs[jnp.asarray(tiles.index)]  # [T, P, 3]
        cand = self._tile_candidates(tiles, pos, mat, geom_xpos)  # [T, g]
        best_t = jnp.full((num_tiles, per_tile), jnp.inf, jnp.float32)
        best_slot = jnp.zeros((num_tiles, per_tile), jnp.int32)
        overflow = jnp.bool_(False)
        for gtype, slots in self._by_type.items():
            if gtype == _PLANE or len(slots) <= self.max_candidates:
                t_min, slot = self._cast_type(
                    gtype, slots, pos, tile_dirs.reshape(-1, 3), geom_xpos, geom_xmat
                )
                t_min, slot = t_min.reshape(num_tiles, per_tile), slot.reshape(num_tiles, per_tile)
            else:
                t_min, slot, over = self._cast_type_culled(
                    gtype, slots, cand[:, slots], pos, tile_dirs, geom_xpos, geom_xmat
                )
                overflow = overflow | over
            closer = t_min < best_t
            best_t = jnp.where(closer, t_min, best_t)
            best_slot = jnp.where(closer, slot, best_slot)
        position = jnp.asarray(tiles.position)
        return best_t.reshape(-1)[position], best_slot.reshape(-1)[position], overflow

    def _cast_type_culled(self, gtype, slots, cand, pos, tile_dirs, geom_xpos, geom_xmat):
        """:meth:`_cast_type` of tiled rays tile_dirs [T, P, 3] from pos [3] against each tile's
        first K = ``max_candidates`` candidates (cand [T, gt] bool), the first F =
        ``spill_tiles`` tiles with more than K cast against the whole type instead: (t [T, P],
        slot [T, P], overflow bool [], more than F tiles had more than K)."""
        slots_j = jnp.asarray(slots, jnp.int32)
        mat = geom_xmat[slots_j]  # [gt, 3, 3]
        centre = jnp.einsum("gji,gj->gi", mat, geom_xpos[slots_j])  # R^T x, [gt, 3]
        o_local = jnp.einsum("gji,j->gi", mat, pos) - centre  # [gt, 3], as _cast_type has it
        num_tiles, per_tile = tile_dirs.shape[:2]
        num, k_max = len(slots), self.max_candidates
        count = jnp.sum(cand, axis=1, dtype=jnp.int32)  # [T]
        # The k-th candidate of a tile (ascending slot order, the order cast's ties follow) by
        # its rank among the tile's candidates: a compare and a sum over [T, K, gt], which a GPU
        # fuses, where a top_k over 10^7 short rows is a sort.
        rank = jnp.cumsum(cand, axis=1, dtype=jnp.int32) - 1  # [T, gt]
        is_kth = cand[:, None, :] & (rank[:, None, :] == jnp.arange(k_max)[None, :, None])
        pick = jnp.sum(jnp.where(is_kth, jnp.arange(num, dtype=jnp.int32), 0), axis=2)  # [T, K]
        live = jnp.arange(k_max) < count[:, None]  # [T, K]: False for fill entries
        mat_c = mat[pick]  # [T, K, 3, 3]
        o_c, size_c = o_local[pick], self._size[slots_j][pick]  # [T, K, 3]
        o = [o_c[:, None, :, i] for i in range(3)]  # [T, 1, K]
        s = [size_c[:, None, :, i] for i in range(3)]
        t = _INTERSECT[gtype](o, _to_local(tile_dirs, mat_c), s)  # [T, P, K]
        t = jnp.where(live[:, None, :], t, jnp.inf)  # a fill entry never wins
        t_min, k = _min_and_index(t)  # [T, P]
        slot = jnp.take_along_axis(slots_j[pick], k, axis=1)
        over = count > k_max  # [T]
        spill = self.spill_tiles
        if spill == 0:
            return t_min, slot, jnp.any(over)
        # The first F overflowing tiles are cast against every geom of the type, exactly as the
        # full cast does; fill entries point one past the last tile, so their writes drop.
        (spilled,) = jnp.nonzero(over, size=min(spill, num_tiles), fill_value=num_tiles)
        rows = jnp.minimum(spilled, num_tiles - 1)
        s_t, s_slot = self._cast_type(
            gtype, slots, pos, tile_dirs[rows].reshape(-1, 3), geom_xpos, geom_xmat
        )
        s_t, s_slot = s_t.reshape(-1, per_tile), s_slot.reshape(-1, per_tile)
        t_min = t_min.at[spilled].set(s_t, mode="drop")
        slot = slot.at[spilled].set(s_slot, mode="drop")
        return t_min, slot, jnp.sum(over, dtype=jnp.int32) > spill

    def _shade(self, origins, dirs, t, slot, geom_xpos, geom_xmat):
        """(rgb [p, 3] uint8, depth [p], seg [p]) of rays [p, 3] whose hits are t, slot [p]."""
        hit = jnp.isfinite(t)
        t_hit = jnp.where(hit, t, 0.0)
        # Normal at the hit point, in the hit geom's frame, then in the world.
        pos, mat = geom_xpos[slot], geom_xmat[slot]  # [p, 3], [p, 3, 3]
        point = origins + t_hit[:, None] * dirs
        local = jnp.einsum("pji,pj->pi", mat, point - pos)
        normal = _local_normal(local, self._gtype[slot], self._size[slot])
        normal = jnp.einsum("pij,pj->pi", mat, normal)
        facing = jnp.sum(normal * dirs, axis=-1)
        normal = jnp.where(facing[:, None] > 0, -normal, normal)  # towards the camera
        lambert = jnp.maximum(jnp.sum(normal * self._to_light, axis=-1), 0.0)
        shade = AMBIENT + DIFFUSE * lambert + HEADLIGHT * jnp.abs(facing)
        color = self._albedo[slot] * shade[:, None]
        rgb = jnp.where(hit[:, None], jnp.clip(color * 255.0 + 0.5, 0.0, 255.0), 0.0)
        seg = jnp.where(hit, self._class[slot], 0)
        return rgb.astype(jnp.uint8), t_hit.astype(jnp.float32), seg.astype(jnp.int32)


def _min_and_index(t):
    """Minimum over the last axis of t [..., g] and its index, ties to the lowest: ([...],
    int32 [...]) in one variadic reduction (no [..., g] gather)."""
    axis = t.ndim - 1
    index = jax.lax.broadcasted_iota(jnp.int32, t.shape, axis)

    def pick(a, b):
        take_a = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] <= b[1]))
        return jnp.where(take_a, a[0], b[0]), jnp.where(take_a, a[1], b[1])

    return jax.lax.reduce((t, index), (jnp.float32(jnp.inf), jnp.int32(0)), pick, (axis,))


def _to_local(w, mat):
    """Vectors w [..., p, 3] in the frames mat [..., g, 3, 3]: v_i = sum_j R_ji w_j as 3 arrays
    [..., p, g], element-wise so XLA fuses them with the hit test and the reduction over geoms."""
    return [
        w[..., 0:1] * mat[..., None, :, 0, i]
        + w[..., 1:2] * mat[..., None, :, 1, i]
        + w[..., 2:3] * mat[..., None, :, 2, i]
        for i in range(3)
    ]


def _flat(rays) -> np.ndarray:
    return np.asarray(rays, dtype=np.float32).reshape(-1, 3)


# --------------------------------------------------------------------------------------------
# Tile culling: cones of rays against bounding spheres


def bounding_radius(gtype, size) -> np.ndarray:
    """Radius [g] float32 of the sphere about each geom's centre that contains it, from its type
    [g] and geom_size [g, 3]; inf for planes (never culled)."""
    gtype, size = np.asarray(gtype), np.asarray(size, np.float64)
    r, h = size[:, 0], size[:, 1]
    radius = np.select(
        [
            gtype == _SPHERE,
            gtype == _CAPSULE,
            gtype == _CYLINDER,
            gtype == _ELLIPSOID,
            gtype == _BOX,
        ],
        [r, r + h, np.hypot(r, h), size.max(axis=1), np.linalg.norm(size, axis=1)],
        default=np.inf,
    )
    return radius.astype(np.float32)


def cone_meets_sphere(axis, half_angle, apex, centres, radii):
    """Whether a ray from ``apex`` within a cone can meet a sphere: [T, g] bool.

    axis [T, 3] unit cone axes, half_angle [T] radians, apex [3] the cones' common apex (the
    camera centre), centres [g, 3], radii [g]. True when the apex is inside the sphere, or the
    angle between the axis and the centre is at most half_angle + asin(r / distance) (the
    sphere's angular radius seen from the apex): every ray that meets the sphere is within that
    of the centre, so False is a proof that no ray of the cone hits it.
    """
    v = centres - apex  # [g, 3]
    dist = jnp.linalg.norm(v, axis=-1)  # [g]
    along = jnp.einsum("ti,gi->tg", axis, v)
    across = jnp.linalg.norm(jnp.cross(axis[:, None, :], v[None, :, :]), axis=-1)  # [T, g]
    # atan2 of both components is accurate at every angle; acos of a dot product loses ~3e-4
    # rad near 0 in float32 (and NaNs past ±1), which is not within CONE_MARGIN.
    angle = jnp.arctan2(across, along)
    spread = jnp.arctan2(radii, jnp.sqrt(jnp.maximum(dist * dist - radii * radii, 0.0)))
    return (dist <= radii)[None, :] | (angle <= half_angle[:, None] + spread[None, :])


def _make_tiles(rays, shape, tile: int) -> _Tiles:
    """Tiles of N = ``tile`` pixels square of a camera's rays [p, 3] (pose frame) whose image
    is ``shape``: [h, w], or [2, S, S] (each lens tiled on its own)."""
    lenses, (h, w) = (1, shape) if len(shape) == 2 else (shape[0], shape[1:])
    rows, cols = -(-h // tile), -(-w // tile)  # tiles per column and row; the last may overhang
    # Pixel (lens, row, col) of every tile entry [lenses, rows, cols, N, N]; entries past the
    # image repeat its last row / column, so they change neither the cone nor the result.
    lens = np.arange(lenses)[:, None, None, None, None]
    row = np.minimum(np.arange(rows)[:, None, None, None] * tile + np.arange(tile)[:, None], h - 1)
    col = np.minimum(np.arange(cols)[:, None, None] * tile + np.arange(tile), w - 1)
    index = (lens * h + row[None]) * w + col[None, None]
    index = index.reshape(lenses * rows * cols, tile * tile).astype(np.int32)
    # Where each pixel sits in the flattened tiles (the inverse map, without the repeats).
    lens, row, col = (a.reshape(-1) for a in np.indices((lenses, h, w)))
    tile_id = (lens * rows + row // tile) * cols + col // tile
    position = (tile_id * tile * tile + (row % tile) * tile + col % tile).astype(np.int32)
    members = np.asarray(rays, np.float64)[index]  # [T, P, 3]
    mean = members.sum(axis=1)
    norm = np.linalg.norm(mean, axis=-1, keepdims=True)
    axis = mean / np.maximum(norm, 1e-12)
    across = np.linalg.norm(np.cross(axis[:, None, :], members), axis=-1)
    angle = np.arctan2(across, np.einsum("ti,tpi->tp", axis, members)).max(axis=1)
    # A tile whose rays cancel out (wider than a hemisphere) has no useful axis: cull nothing.
    half_angle = np.where(norm[:, 0] > 1e-6, angle + CONE_MARGIN, np.pi)
    return _Tiles(
        index=index,
        position=position,
        axis=axis.astype(np.float32),
        half_angle=half_angle.astype(np.float32),
    )


# --------------------------------------------------------------------------------------------
# Ray-primitive intersection in the geom frame. o: 3 arrays [1, g] (origin), d: 3 arrays [p, g]
# (unit direction), s: 3 arrays [1, g] (geom_size). Return t [p, g]: the nearest hit > _EPS,
# inf on a miss.


def _first_root(a, b, c):
    """Smallest root > _EPS of a t² + 2 b t + c = 0 (a > 0); inf if none."""
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    safe_a = jnp.maximum(a, 1e-12)
    t0 = (-b - sq) / safe_a
    t1 = (-b + sq) / safe_a
    t = jnp.where(t0 > _EPS, t0, jnp.where(t1 > _EPS, t1, jnp.inf))
    return jnp.where((disc >= 0.0) & (a > 1e-12), t, jnp.inf)


def _sphere_at(o, d, radius, z_center):
    oz = o[2] - z_center
    b = o[0] * d[0] + o[1] * d[1] + oz * d[2]
    c = o[0] * o[0] + o[1] * o[1] + oz * oz - radius * radius
    return _first_root(jnp.ones_like(b), b, c)


def _cylinder_side(o, d, radius, half):
    """Hit of the infinite cylinder x² + y² = r², kept where |z| ≤ half."""
    a = d[0] * d[0] + d[1] * d[1]
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - radius * radius
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    safe_a = jnp.maximum(a, 1e-12)
    ok = (disc >= 0.0) & (a > 1e-12)
    best = jnp.inf
    for root in ((-b - sq) / safe_a, (-b + sq) / safe_a):  # nearer root first
        z = o[2] + root * d[2]
        good = ok & (root > _EPS) & (jnp.abs(z) <= half)
        best = jnp.where(good & ~jnp.isfinite(best), root, best)
    return best


def _plane(o, d, s):
    # One-sided like MuJoCo's planes: seen only from the +z side. size[0] or [1] = 0: infinite.
    t = -o[2] / jnp.where(jnp.abs(d[2]) > 1e-12, d[2], -1e-12)
    x = o[0] + t * d[0]
    y = o[1] + t * d[1]
    inside = ((s[0] <= 0) | (jnp.abs(x) <= s[0])) & ((s[1] <= 0) | (jnp.abs(y) <= s[1]))
    good = (o[2] > 0) & (d[2] < 0) & (t > _EPS) & inside
    return jnp.where(good, t, jnp.inf)


def _sphere(o, d, s):
    return _sphere_at(o, d, s[0], 0.0)


def _ellipsoid(o, d, s):
    os_ = [o[i] / s[i] for i in range(3)]
    ds_ = [d[i] / s[i] for i in range(3)]
    a = ds_[0] ** 2 + ds_[1] ** 2 + ds_[2] ** 2
    b = os_[0] * ds_[0] + os_[1] * ds_[1] + os_[2] * ds_[2]
    c = os_[0] ** 2 + os_[1] ** 2 + os_[2] ** 2 - 1.0
    return _first_root(a, b, c)


def _capsule(o, d, s):
    radius, half = s[0], s[1]
    t = _cylinder_side(o, d, radius, half)
    t = jnp.minimum(t, _sphere_at(o, d, radius, half))
    return jnp.minimum(t, _sphere_at(o, d, radius, -half))


def _cylinder(o, d, s):
    radius, half = s[0], s[1]
    t = _cylinder_side(o, d, radius, half)
    safe_dz = jnp.where(jnp.abs(d[2]) > 1e-12, d[2], 1e-12)
    for z_cap in (half, -half):
        tc = (z_cap - o[2]) / safe_dz
        x = o[0] + tc * d[0]
        y = o[1] + tc * d[1]
        good = (tc > _EPS) & (x * x + y * y <= radius * radius)
        t = jnp.minimum(t, jnp.where(good, tc, jnp.inf))
    return t


def _box(o, d, s):
    near = -jnp.inf
    far = jnp.inf
    for i in range(3):
        inv = 1.0 / jnp.where(jnp.abs(d[i]) > 1e-12, d[i], 1e-12)
        t1 = (-s[i] - o[i]) * inv
        t2 = (s[i] - o[i]) * inv
        near = jnp.maximum(near, jnp.minimum(t1, t2))
        far = jnp.minimum(far, jnp.maximum(t1, t2))
    t = jnp.where(near > _EPS, near, far)  # from inside a box, its far wall
    return jnp.where((near <= far) & (t > _EPS), t, jnp.inf)


_INTERSECT = {
    _PLANE: _plane,
    _SPHERE: _sphere,
    _CAPSULE: _capsule,
    _ELLIPSOID: _ellipsoid,
    _CYLINDER: _cylinder,
    _BOX: _box,
}


def _local_normal(p, gtype, size):
    """Outward normal [p, 3] at surface points p [p, 3] (geom frame) of geoms of type [p]."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    s0, s1 = size[:, 0], size[:, 1]
    zero, one = jnp.zeros_like(x), jnp.ones_like(x)
    plane = jnp.stack([zero, zero, one], -1)
    sphere = p
    ellipsoid = p / jnp.maximum(size * size, 1e-12)
    capsule = jnp.stack([x, y, z - jnp.clip(z, -s1, s1)], -1)
    on_cap = jnp.abs(jnp.abs(z) - s1) < jnp.abs(jnp.sqrt(x * x + y * y) - s0)
    cylinder = jnp.where(
        on_cap[:, None], jnp.stack([zero, zero, jnp.sign(z)], -1), jnp.stack([x, y, zero], -1)
    )
    ratio = jnp.abs(p) / jnp.maximum(size, 1e-9)
    axis = jnp.argmax(ratio, axis=-1)
    box = jax.nn.one_hot(axis, 3, dtype=p.dtype) * jnp.sign(p)
    normal = plane
    for gt, n in (
        (_SPHERE, sphere),
        (_ELLIPSOID, ellipsoid),
        (_CAPSULE, capsule),
        (_CYLINDER, cylinder),
        (_BOX, box),
    ):
        normal = jnp.where((gtype == gt)[:, None], n, normal)
    norm = jnp.linalg.norm(normal, axis=-1, keepdims=True)
    return normal / jnp.maximum(norm, 1e-12)


PANO_SOURCES = ("direct", "fisheye")  # how the ERP panorama is made (see FisheyePano)


def fisheye_size_for(pano_height: int, fov_deg: float = DEFAULT_FISHEYE_FOV_DEG) -> int:
    """Lens image side S whose angular resolution (fov / S) matches an ERP of height H (π / H)."""
    return int(math.ceil(pano_height * fov_deg / 180.0))


class FisheyePano:
    """A renderer whose panorama goes through the robot's dual-fisheye path.

    Wraps a :class:`Renderer` that renders ``fisheye_name`` (kind dual_fisheye, frame = the
    panorama rig) in place of the ERP camera; :meth:`render` returns the same dict as a direct
    renderer (``pano_name`` → ERP {"rgb" [H, 2H, 3] uint8, "depth" [H, 2H], "seg" [H, 2H]}), plus
    the raw pair under ``fisheye_name`` ({"rgb" [2, S, S, 3], ...}) when ``keep_fisheye``.
    """

    def __init__(
        self,
        renderer: Renderer,
        *,
        pano_name: str,
        fisheye_name: str,
        pano_height: int,
        fov_deg: float = DEFAULT_FISHEYE_FOV_DEG,
        keep_fisheye: bool = False,
    ):
        self.renderer = renderer
        self.pano_name, self.fisheye_name = pano_name, fisheye_name
        self.pano_height, self.pano_width = int(pano_height), 2 * int(pano_height)
        self.fov = math.radians(fov_deg)
        self.keep_fisheye = bool(keep_fisheye)
        spec = next((c for c in renderer.cameras if c.name == fisheye_name), None)
        if spec is None or spec.kind != "dual_fisheye":
            raise ValueError(f"renderer has no dual_fisheye camera named {fisheye_name!r}")
        self.size = spec.height
        lens, row, col = spherical.dual_fisheye_nearest(
            self.size, self.pano_height, self.pano_width, self.fov
        )
        self._nearest = (jnp.asarray(lens), jnp.asarray(row), jnp.asarray(col))

    @property
    def cameras(self) -> tuple[CameraSpec, ...]:
        return self.renderer.cameras

    def stitch(self, fisheye: dict) -> dict:
        """ERP {"rgb", "depth", "seg"} of one rendered fisheye pair {"rgb" [2, S, S, 3], ...}."""
        rgb = spherical.dual_fisheye_to_erp(
            fisheye["rgb"], self.pano_height, self.pano_width, self.fov, xp=jnp
        )
        lens, row, col = self._nearest
        return {
            "rgb": jnp.clip(jnp.round(rgb), 0, 255).astype(jnp.uint8),
            "depth": fisheye["depth"][lens, row, col],
            "seg": fisheye["seg"][lens, row, col],
        }

    def render(self, data) -> dict[str, dict[str, jax.Array]]:
        """As :meth:`Renderer.render`, the panorama stitched from the fisheye pair. Jittable."""
        out = dict(self.renderer.render(data))
        fisheye = out[self.fisheye_name] if self.keep_fisheye else out.pop(self.fisheye_name)
        out[self.pano_name] = self.stitch(fisheye)
        return out

    def render_batch(self, data) -> dict[str, dict[str, jax.Array]]:
        """:meth:`render` vmapped over a leading env axis of batched MJX data (jit it outside)."""
        # The wrapped renderer's own batch entry, so a tiled one decides its fallback once.
        out = dict(self.renderer.render_batch(data))
        fisheye = out[self.fisheye_name] if self.keep_fisheye else out.pop(self.fisheye_name)
        out[self.pano_name] = jax.vmap(self.stitch)(fisheye)
        return out
