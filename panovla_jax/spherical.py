"""Spherical geometry of the panorama: ERP images, perspective views and the dual fisheye.

Shared by the model (geometry channels, latitude-weighted losses), the data pipeline and the
simulator's renderer. Every function takes ``xp`` (``numpy`` or ``jax.numpy``) and, with
``xp=jax.numpy``, traces under ``jit``; image sizes, fields of view and blend widths are Python
numbers (static), angles of views (yaw, pitch) may be traced.

Frame convention (robot / camera-rig frame): x forward, y left, z up.
    longitude  φ = atan2(y, x)   0 forward, +π/2 left, ±π backward
    latitude   θ = asin(z)       +π/2 up, −π/2 down
    direction  d(φ, θ) = (cos θ cos φ, cos θ sin φ, sin θ)

Equirectangular projection (ERP): an image of H rows × W = 2H columns. Pixel (v, u) has its
centre at
    φ = π − 2π (u + 0.5) / W      (the centre column looks forward, the left half looks left)
    θ = π/2 − π (v + 0.5) / H     (row 0 is next to the zenith)
Continuous pixel coordinates put pixel centres at integers: u ∈ [0, W) wraps around in
longitude (u = W − 0.5 lies between the last and the first column), v ∈ [−0.5, H − 0.5].

Camera frames (pinhole and fisheye) look along +x with y left and z up, so the image's u axis
(to the right) is −y and its v axis (down) is −z. A view with yaw ψ and pitch α maps camera-frame
directions to rig-frame ones by ``rotation_yaw_pitch(ψ, α) @ d_cam``.

Dual fisheye (the top camera): two equidistant lenses (r = f·angle from the optical axis) back
to back. Lens 0 looks forward (+x); lens 1 looks backward (−x), its frame being lens 0's frame
turned by yaw π (up stays up). Each lens has a field of view ``fov`` (default 200°) whose image
circle fills its square image, so the two circles overlap in a band around the plane x = 0,
where ``dual_fisheye_to_erp`` blends them linearly over ``blend_width`` (the seam band).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

STACKED_YAWS = (0.0, 2.0 * math.pi / 3.0, -2.0 * math.pi / 3.0)  # forward, left, right
# Left-to-right order of the views in the stacked pano: left view, forward view, right view, so
# that (as in the ERP) the left of the image looks left and the centre looks forward.
STACKED_ORDER = (1, 0, 2)  # indices into STACKED_YAWS

DEFAULT_FISHEYE_FOV = math.radians(200.0)
# Half the 20° overlap of two 200° lenses: the band stays a few pixels inside both image
# circles, so bilinear taps never reach the black outside of a circle.
DEFAULT_BLEND_WIDTH = math.radians(10.0)
FISHEYE_LENS_YAWS = (0.0, math.pi)  # lens 0 forward, lens 1 backward


def erp_angles(height: int, width: int, xp=np):
    """Longitude and latitude of ERP pixel centres: (lon [H, W], lat [H, W]) in radians."""
    u = xp.arange(width) + 0.5
    v = xp.arange(height) + 0.5
    lon = math.pi - 2.0 * math.pi * u / width  # [W]
    lat = math.pi / 2.0 - math.pi * v / height  # [H]
    lon_grid, lat_grid = xp.meshgrid(lon, lat)  # 'xy' indexing: both [H, W]
    return lon_grid, lat_grid


def _angles_to_dirs(lon, lat, xp):
    cos_lat = xp.cos(lat)
    return xp.stack([cos_lat * xp.cos(lon), cos_lat * xp.sin(lon), xp.sin(lat)], axis=-1)


def erp_rays(height: int, width: int, xp=np):
    """Unit directions of ERP pixel centres, [H, W, 3] in the rig frame."""
    lon, lat = erp_angles(height, width, xp)
    return _angles_to_dirs(lon, lat, xp)


def rays_to_erp_pixels(dirs, height: int, width: int, xp=np):
    """Directions [..., 3] (any non-zero length) → continuous ERP pixel coords (u [...], v [...]).

    u ∈ [0, W) wraps in longitude; v ∈ [−0.5, H − 0.5]; integers are pixel centres.
    """
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    lon = xp.arctan2(y, x)
    lat = xp.arctan2(z, xp.sqrt(x * x + y * y))
    u = xp.mod((math.pi - lon) * (width / (2.0 * math.pi)) - 0.5, width)
    u = xp.where(u >= width, u - width, u)  # mod of a tiny negative number rounds up to W
    v = (math.pi / 2.0 - lat) * (height / math.pi) - 0.5
    return u, v


def erp_latitude_weights(height: int, xp=np):
    """cos(latitude) of each ERP row centre, [H]: the solid angle per pixel, up to a constant."""
    v = xp.arange(height) + 0.5
    return xp.cos(math.pi / 2.0 - math.pi * v / height)


def _as_float(image, xp):
    image = xp.asarray(image)
    if not xp.issubdtype(image.dtype, xp.floating):
        image = image.astype(xp.float32)
    return image


def _bilinear(image, u, v, wrap_u: bool, xp):
    """Bilinear taps of image [H, W, C] at continuous pixel coords u, v [...] → [..., C].

    Pixel centres are integers. u wraps modulo W when ``wrap_u``, else clamps; v clamps.
    """
    height, width = image.shape[0], image.shape[1]
    if not wrap_u:
        u = xp.clip(u, 0.0, width - 1.0)
    v = xp.clip(v, 0.0, height - 1.0)
    u0 = xp.floor(u)
    v0 = xp.floor(v)
    fu = (u - u0)[..., None]
    fv = (v - v0)[..., None]
    if wrap_u:
        u0i = xp.mod(u0, width).astype(xp.int32)
        u1i = xp.mod(u0i + 1, width)
    else:
        u0i = u0.astype(xp.int32)
        u1i = xp.minimum(u0i + 1, width - 1)
    v0i = v0.astype(xp.int32)
    v1i = xp.minimum(v0i + 1, height - 1)
    top = image[v0i, u0i] * (1.0 - fu) + image[v0i, u1i] * fu
    bottom = image[v1i, u0i] * (1.0 - fu) + image[v1i, u1i] * fu
    return top * (1.0 - fv) + bottom * fv


def sample_erp(erp, u, v, xp=np):
    """Bilinear samples of an ERP [H, W, C] at continuous pixel coords u, v [...] → [..., C].

    Wraps around in longitude (across the ±π seam) and clamps in latitude. Integer images are
    sampled as float32.
    """
    return _bilinear(_as_float(erp, xp), u, v, wrap_u=True, xp=xp)


def rotation_yaw_pitch(yaw, pitch, xp=np):
    """[3, 3] rotation, camera frame → rig frame, of a view whose optical axis (+x) has the
    given yaw (about z, +left) and pitch (about y, +up); the view has no roll.

    Its columns are the view's forward, left and up axes in the rig frame.
    """
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    cp, sp = xp.cos(pitch), xp.sin(pitch)
    zero = xp.zeros_like(cy)
    # R = Rz(yaw) @ Ry(-pitch): a positive rotation about y would tilt the axis down.
    return xp.stack(
        [
            xp.stack([cy * cp, -sy, -cy * sp]),
            xp.stack([sy * cp, cy, -sy * sp]),
            xp.stack([sp, zero, cp]),
        ]
    )


def _image_plane_offsets(height: int, width: int, xp):
    """Offsets of pixel centres from the image centre: (x right [H, W], y down [H, W])."""
    x = xp.arange(width) + 0.5 - width / 2.0
    y = xp.arange(height) + 0.5 - height / 2.0
    return xp.meshgrid(x, y)


def pinhole_rays(height: int, width: int, fov_x, xp=np):
    """Unit directions [H, W, 3] of a pinhole camera's pixel centres, in its camera frame.

    The camera looks along +x (y left, z up); image u to the right is −y, v down is −z. Pixels
    are square; ``fov_x`` (radians) is the horizontal field of view.
    """
    x, y = _image_plane_offsets(height, width, xp)
    focal = (width / 2.0) / xp.tan(fov_x / 2.0)
    dirs = xp.stack([xp.ones_like(x) * focal, -x, -y], axis=-1)
    return dirs / xp.linalg.norm(dirs, axis=-1, keepdims=True)


def erp_to_perspective(erp, yaw, pitch, fov_x, out_h: int, out_w: int, xp=np):
    """Perspective view [out_h, out_w, C] of an ERP [H, W, C] looking at (yaw, pitch)."""
    rotation = rotation_yaw_pitch(yaw, pitch, xp)
    dirs = pinhole_rays(out_h, out_w, fov_x, xp) @ rotation.T  # [out_h, out_w, 3], rig frame
    u, v = rays_to_erp_pixels(dirs, erp.shape[0], erp.shape[1], xp)
    return sample_erp(erp, u, v, xp)


def stacked_pano(erp, view_h: int, view_w: int, fov_x=2.0 * math.pi / 3.0, xp=np):
    """The "stacked pano" baseline input [view_h, 3·view_w, C]: three level perspective views
    at the yaws of ``STACKED_YAWS``, laid out left to right as left, forward, right."""
    views = [
        erp_to_perspective(erp, STACKED_YAWS[i], 0.0, fov_x, view_h, view_w, xp)
        for i in STACKED_ORDER
    ]
    return xp.concatenate(views, axis=1)


def fisheye_rays(size: int, fov=DEFAULT_FISHEYE_FOV, xp=np):
    """Directions of an equidistant fisheye image's pixel centres, in its lens frame.

    Returns (dirs [S, S, 3] unit vectors, valid [S, S] bool: inside the image circle). The image
    circle of radius S/2 spans angles up to fov/2 from the optical axis (+x); u to the right is
    −y and v down is −z, as for the pinhole camera.
    """
    x, y = _image_plane_offsets(size, size, xp)
    radius = xp.sqrt(x * x + y * y)
    angle = radius * (fov / 2.0) / (size / 2.0)
    safe_radius = xp.where(radius > 0, radius, 1.0)
    sin_angle = xp.sin(angle)
    dirs = xp.stack(
        [xp.cos(angle), -sin_angle * x / safe_radius, -sin_angle * y / safe_radius], axis=-1
    )
    valid = radius <= size / 2.0
    return dirs, valid


def _lens_frame(dirs_rig, lens: int):
    """Rig-frame directions [..., 3] → the lens's frame (lens 1 is turned by yaw π)."""
    if lens == 0:
        return dirs_rig
    return dirs_rig * np.array([-1.0, -1.0, 1.0], dtype=np.float32)


def dual_fisheye_rays(size: int, fov=DEFAULT_FISHEYE_FOV, xp=np):
    """Rig-frame directions of both lenses' pixels: (dirs [2, S, S, 3], valid [S, S] bool).

    Rendering a dual-fisheye frame from a scene (or an ERP) means sampling it along these rays.
    """
    dirs, valid = fisheye_rays(size, fov, xp)
    return xp.stack([_lens_frame(dirs, 0), _lens_frame(dirs, 1)]), valid


def _fisheye_pixels(dirs_lens, size: int, fov, xp):
    """Lens-frame directions [..., 3] → continuous fisheye pixel coords (u [...], v [...])."""
    a, b, c = dirs_lens[..., 0], dirs_lens[..., 1], dirs_lens[..., 2]
    rho = xp.sqrt(b * b + c * c)
    angle = xp.arctan2(rho, a)
    radius = angle * (size / 2.0) / (fov / 2.0)
    safe_rho = xp.where(rho > 0, rho, 1.0)
    u = -b / safe_rho * radius + size / 2.0 - 0.5
    v = -c / safe_rho * radius + size / 2.0 - 0.5
    return u, v


def _check_fisheye(fov, blend_width):
    fov, blend_width = float(fov), float(blend_width)
    overlap = fov - math.pi
    if not (0.0 < blend_width <= overlap):
        raise ValueError(
            f"blend_width must be in (0, fov - 180°] = (0, {math.degrees(overlap):.2f}°] so the "
            f"seam band lies inside both image circles; got blend_width="
            f"{math.degrees(blend_width):.2f}° with fov={math.degrees(fov):.2f}°"
        )


def _lens0_weight(dirs_rig, blend_width, xp):
    """Blend weight [...] of lens 0 for rig-frame directions [..., 3]; lens 1 gets 1 − w.

    Each lens's margin is its angle to its own circle's boundary, m_k = fov/2 − angle_k. The
    weight goes linearly from 1 to 0 as m_0 − m_1 (= π − 2·angle_0) goes from +blend_width to
    −blend_width, i.e. across a band of width blend_width centred on the plane x = 0.
    """
    x = dirs_rig[..., 0]
    angle0 = xp.arctan2(xp.sqrt(dirs_rig[..., 1] ** 2 + dirs_rig[..., 2] ** 2), x)
    margin_difference = math.pi - 2.0 * angle0
    return xp.clip(0.5 + margin_difference / (2.0 * blend_width), 0.0, 1.0)


def dual_fisheye_to_erp(
    fisheye,
    out_h: int,
    out_w: int,
    fov=DEFAULT_FISHEYE_FOV,
    blend_width=DEFAULT_BLEND_WIDTH,
    xp=np,
    lenses=None,
):
    """The spherical reprojection Π_sph: dual fisheye [2, S, S, C] → ERP [out_h, out_w, C].

    Each ERP pixel's ray is projected into both lenses and sampled bilinearly; inside the seam
    band the two samples are blended linearly (see ``_lens0_weight``), outside it the lens that
    faces the ray is used alone. With ``lenses`` (two :class:`FisheyeLens`, a real camera's
    calibration) ``fisheye`` is the two raw lens images ([2, h, w, C], or a pair of [h_k, w_k, C])
    and ``fov`` is ignored; see :func:`calibrated_dual_fisheye_maps`.
    """
    if lenses is not None:
        maps = calibrated_dual_fisheye_maps(lenses, out_h, out_w, blend_width, xp)
        return remap_dual_fisheye(fisheye, maps, xp)
    _check_fisheye(fov, blend_width)
    fisheye = _as_float(fisheye, xp)
    if fisheye.ndim != 4 or fisheye.shape[0] != 2 or fisheye.shape[1] != fisheye.shape[2]:
        raise ValueError(
            f"fisheye must be [2, S, S, C] (two square lens images); got {fisheye.shape}"
        )
    size = fisheye.shape[1]
    dirs = erp_rays(out_h, out_w, xp)  # [out_h, out_w, 3]
    samples = []
    for lens in (0, 1):
        u, v = _fisheye_pixels(_lens_frame(dirs, lens), size, fov, xp)
        samples.append(_bilinear(fisheye[lens], u, v, wrap_u=False, xp=xp))
    w0 = _lens0_weight(dirs, blend_width, xp)[..., None]
    return w0 * samples[0] + (1.0 - w0) * samples[1]


def seam_band_mask(
    out_h: int, out_w: int, fov=DEFAULT_FISHEYE_FOV, blend_width=DEFAULT_BLEND_WIDTH, xp=np
):
    """[out_h, out_w] bool: ERP pixels where both lenses contribute to ``dual_fisheye_to_erp``."""
    _check_fisheye(fov, blend_width)
    w0 = _lens0_weight(erp_rays(out_h, out_w, xp), blend_width, xp)
    return (w0 > 0.0) & (w0 < 1.0)


# ------------------------------------------------------------------ calibrated dual fisheye
#
# A real dual-fisheye camera deviates from the ideal model above: each lens's image circle has
# its own centre and radius inside its image (which need not be square), its own field of view,
# and the back lens is not exactly turned by yaw π. A ``FisheyeLens`` carries one lens's
# calibration; the equidistant projection is kept (r = radius · angle / (fov / 2)).


@dataclasses.dataclass(frozen=True)
class FisheyeLens:
    """Calibration of one lens of a dual fisheye (equidistant projection)."""

    centre: tuple[float, float]  # (u, v) px where the optical axis meets the lens image
    radius: float  # px, image-circle radius: the image radius at angle fov / 2
    fov: float  # rad, the lens's full field of view
    rotation: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # 3×3, lens → rig


def ideal_lenses(size: int, fov=DEFAULT_FISHEYE_FOV) -> tuple[FisheyeLens, FisheyeLens]:
    """The calibration equivalent to the ideal model: circles filling S×S images, back to back."""
    c = size / 2.0 - 0.5
    back = ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))  # yaw π
    return (
        FisheyeLens((c, c), size / 2.0, float(fov)),
        FisheyeLens((c, c), size / 2.0, float(fov), back),
    )


def calibrated_fisheye_rays(lens: FisheyeLens, height: int, width: int, xp=np):
    """Rig-frame directions of a calibrated lens image's pixel centres.

    Returns (dirs [height, width, 3] unit vectors, valid [height, width] bool: inside the
    image circle). Rendering a camera's raw frame means sampling a scene along these rays.
    """
    u = xp.arange(width, dtype=xp.float32)[None, :] - lens.centre[0]
    v = xp.arange(height, dtype=xp.float32)[:, None] - lens.centre[1]
    u, v = u + 0.0 * v, v + 0.0 * u  # both [height, width]
    radius = xp.sqrt(u * u + v * v)
    angle = radius * (lens.fov / 2.0) / lens.radius
    safe = xp.where(radius > 0, radius, 1.0)
    s = xp.sin(angle)
    dirs_lens = xp.stack([xp.cos(angle), -s * u / safe, -s * v / safe], axis=-1)
    rot = xp.asarray(lens.rotation, dtype=xp.float32)
    return dirs_lens @ rot.T, radius <= lens.radius


def calibrated_dual_fisheye_maps(
    lenses, out_h: int, out_w: int, blend_width=DEFAULT_BLEND_WIDTH, xp=np
):
    """Where each ERP pixel samples a calibrated dual fisheye, computed once per calibration.

    Returns (u [2, out_h, out_w], v [2, out_h, out_w]) continuous pixel coordinates in each
    lens image, and w0 [out_h, out_w], lens 0's blend weight (lens 1 gets 1 − w0). The weight
    follows ``_lens0_weight`` with each lens's own margin m_k = fov_k / 2 − angle_k, which for
    the ideal calibration is the same band around x = 0.
    """
    if len(lenses) != 2:
        raise ValueError(f"a dual fisheye has 2 lenses, got {len(lenses)}")
    _check_fisheye(min(lens.fov for lens in lenses), blend_width)
    dirs = erp_rays(out_h, out_w, xp)  # [out_h, out_w, 3]
    us, vs, margins = [], [], []
    for lens in lenses:
        rot = xp.asarray(lens.rotation, dtype=xp.float32)
        d = dirs @ rot  # rig → lens: Rᵀ d
        a, b, c = d[..., 0], d[..., 1], d[..., 2]
        rho = xp.sqrt(b * b + c * c)
        angle = xp.arctan2(rho, a)
        r = angle * lens.radius / (lens.fov / 2.0)
        safe = xp.where(rho > 0, rho, 1.0)
        us.append(lens.centre[0] - b / safe * r)
        vs.append(lens.centre[1] - c / safe * r)
        margins.append(lens.fov / 2.0 - angle)
    w0 = xp.clip(0.5 + (margins[0] - margins[1]) / (2.0 * blend_width), 0.0, 1.0)
    return xp.stack(us), xp.stack(vs), w0


def remap_dual_fisheye(images, maps, xp=np):
    """Apply ``calibrated_dual_fisheye_maps``: two lens images [h_k, w_k, C] → ERP [H, W, C]."""
    u, v, w0 = maps
    samples = [_bilinear(_as_float(images[k], xp), u[k], v[k], wrap_u=False, xp=xp) for k in (0, 1)]
    w0 = w0[..., None]
    return w0 * samples[0] + (1.0 - w0) * samples[1]


def dual_fisheye_nearest(
    size: int, out_h: int, out_w: int, fov=DEFAULT_FISHEYE_FOV, blend_width=DEFAULT_BLEND_WIDTH
):
    """Nearest-pixel version of :func:`dual_fisheye_to_erp`, for values that must not be
    blended (class ids, depth across edges): for each ERP pixel the lens of larger blend weight
    and its nearest pixel there.

    Returns (lens [out_h, out_w] int32, row [out_h, out_w] int32, col [out_h, out_w] int32);
    index a [2, S, S, ...] fisheye pair as ``fisheye[lens, row, col]``.
    """
    _check_fisheye(fov, blend_width)
    dirs = erp_rays(out_h, out_w, np)
    lens = np.where(_lens0_weight(dirs, blend_width, np) >= 0.5, 0, 1).astype(np.int32)
    rows, cols = [], []
    for k in (0, 1):
        u, v = _fisheye_pixels(_lens_frame(dirs, k), size, fov, np)
        cols.append(np.clip(np.round(u), 0, size - 1).astype(np.int32))
        rows.append(np.clip(np.round(v), 0, size - 1).astype(np.int32))
    row = np.where(lens == 0, rows[0], rows[1])
    col = np.where(lens == 0, cols[0], cols[1])
    return lens, row, col
