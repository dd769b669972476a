import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panovla_jax import spherical

H, W = 64, 128


def _smooth_pattern_erp(height, width):
    """A smooth colour field on the sphere, [H, W, 3], defined through directions."""
    d = spherical.erp_rays(height, width)
    return np.stack(
        [
            0.5 + 0.3 * np.sin(2.0 * d[..., 0] + d[..., 2]),
            0.5 + 0.3 * np.cos(1.5 * d[..., 1] - d[..., 0]),
            0.5 + 0.2 * d[..., 2] + 0.1 * d[..., 0] * d[..., 1],
        ],
        axis=-1,
    )


def _render_dual_fisheye(erp, size, fov):
    dirs, valid = spherical.dual_fisheye_rays(size, fov)
    lenses = [
        spherical.sample_erp(erp, *spherical.rays_to_erp_pixels(d, *erp.shape[:2])) for d in dirs
    ]
    return np.stack(lenses) * valid[None, :, :, None]


def test_erp_rays_unit_and_round_trip():
    rays = spherical.erp_rays(H, W)
    assert rays.shape == (H, W, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    u, v = spherical.rays_to_erp_pixels(rays, H, W)
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(u, cols, atol=1e-9)
    np.testing.assert_allclose(v, rows, atol=1e-9)
    # Non-unit directions map to the same pixels.
    u2, v2 = spherical.rays_to_erp_pixels(3.7 * rays, H, W)
    np.testing.assert_allclose(u2, u, atol=1e-9)
    np.testing.assert_allclose(v2, v, atol=1e-9)


def test_documented_directions_land_at_documented_pixels():
    dirs = np.array(
        [[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [-1.0, 0, 0], [0, 0, 1.0], [0, 0, -1.0]]
    )
    u, v = spherical.rays_to_erp_pixels(dirs, H, W)
    # forward: centre column; left: quarter width (left half looks left); right: three quarters.
    np.testing.assert_allclose(u[:4], [W / 2 - 0.5, W / 4 - 0.5, 3 * W / 4 - 0.5, W - 0.5])
    np.testing.assert_allclose(v[:4], H / 2 - 0.5)
    # zenith above row 0, nadir below the last row
    np.testing.assert_allclose(v[4:], [-0.5, H - 0.5])
    # the pixels either side of the centre of the ERP look forward
    rays = spherical.erp_rays(H, W)
    centre = rays[H // 2 - 1 : H // 2 + 1, W // 2 - 1 : W // 2 + 1].mean(axis=(0, 1))
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [1, 0, 0], atol=1e-12)
    assert rays[H // 2, W // 4, 1] > 0.99  # left
    assert rays[0, 0, 2] > 0.99  # up


def test_latitude_weights():
    weights = spherical.erp_latitude_weights(H)
    _, lat = spherical.erp_angles(H, W)
    np.testing.assert_allclose(weights, np.cos(lat[:, 0]))
    assert weights.min() > 0 and np.allclose(weights, weights[::-1])


def test_sample_erp_wraps_in_longitude_and_clamps_in_latitude():
    rng = np.random.default_rng(0)
    erp = rng.normal(size=(H, W, 2))
    # Exactly at pixel centres: the pixel itself.
    np.testing.assert_allclose(spherical.sample_erp(erp, np.array(5.0), np.array(7.0)), erp[7, 5])
    # Half way across the ±π seam: the mean of the last and first columns.
    out = spherical.sample_erp(erp, np.array(W - 0.5), np.array(10.0))
    np.testing.assert_allclose(out, 0.5 * (erp[10, -1] + erp[10, 0]))
    # u beyond W wraps, so does negative u.
    np.testing.assert_allclose(
        spherical.sample_erp(erp, np.array(W + 3.0), np.array(2.0)), erp[2, 3]
    )
    np.testing.assert_allclose(spherical.sample_erp(erp, np.array(-1.0), np.array(2.0)), erp[2, -1])
    # Latitude clamps at the poles.
    np.testing.assert_allclose(spherical.sample_erp(erp, np.array(4.0), np.array(-0.5)), erp[0, 4])
    np.testing.assert_allclose(
        spherical.sample_erp(erp, np.array(4.0), np.array(H + 2.0)), erp[-1, 4]
    )


def test_rotation_axes():
    yaw, pitch = 0.7, 0.3
    r = spherical.rotation_yaw_pitch(yaw, pitch)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)
    forward = r @ np.array([1.0, 0, 0])
    u, v = spherical.rays_to_erp_pixels(forward, H, W)
    lon = math.pi - 2 * math.pi * (u + 0.5) / W
    lat = math.pi / 2 - math.pi * (v + 0.5) / H
    np.testing.assert_allclose([lon, lat], [yaw, pitch], atol=1e-12)
    assert abs((r @ np.array([0, 1.0, 0]))[2]) < 1e-12  # no roll: the left axis stays level


def test_pinhole_rays_geometry():
    fov = math.radians(90)
    rays = spherical.pinhole_rays(32, 48, fov)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0)
    # right of the image looks right (−y), top looks up (+z)
    assert rays[16, -1, 1] < 0 and rays[0, 24, 2] > 0
    # square pixels on an image plane whose edges (not edge pixel centres) are at ±fov_x / 2
    tan_half = math.tan(fov / 2)
    right = rays[16, -1]
    np.testing.assert_allclose(-right[1] / right[0], tan_half * (24 - 0.5) / 24)
    top = rays[0, 24]
    np.testing.assert_allclose(top[2] / top[0], tan_half * (16 - 0.5) / 24)


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.0), (2.0, -0.4), (-3.0, 0.5)])
def test_perspective_of_direction_erp_recovers_pinhole_rays(yaw, pitch):
    erp = spherical.erp_rays(128, 256)  # an ERP whose pixels hold their own direction
    view = spherical.erp_to_perspective(erp, yaw, pitch, math.radians(90), 24, 32)
    expected = (
        spherical.pinhole_rays(24, 32, math.radians(90))
        @ spherical.rotation_yaw_pitch(yaw, pitch).T
    )
    np.testing.assert_allclose(view, expected, atol=2e-3)


def test_stacked_pano_layout():
    erp = _smooth_pattern_erp(H, W)
    stacked = spherical.stacked_pano(erp, 20, 24)
    assert stacked.shape == (20, 72, 3)
    fov = 2 * math.pi / 3
    np.testing.assert_allclose(
        stacked[:, 24:48], spherical.erp_to_perspective(erp, 0.0, 0.0, fov, 20, 24)
    )
    np.testing.assert_allclose(
        stacked[:, :24], spherical.erp_to_perspective(erp, 2 * math.pi / 3, 0.0, fov, 20, 24)
    )
    np.testing.assert_allclose(
        stacked[:, 48:], spherical.erp_to_perspective(erp, -2 * math.pi / 3, 0.0, fov, 20, 24)
    )


def test_fisheye_rays_equidistant():
    size, fov = 64, math.radians(200)
    dirs, valid = spherical.fisheye_rays(size, fov)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-12)
    x = np.arange(size) + 0.5 - size / 2
    radius = np.hypot(*np.meshgrid(x, x))
    angle = np.arccos(np.clip(dirs[..., 0], -1, 1))
    np.testing.assert_allclose(angle, radius / (size / 2) * fov / 2, atol=1e-9)  # r = f·angle
    np.testing.assert_array_equal(valid, radius <= size / 2)
    assert dirs[size // 2, -1, 1] < 0 and dirs[0, size // 2, 2] > 0  # right is −y, top is +z
    # a 200° lens sees a little behind itself
    assert dirs[valid][:, 0].min() < -0.15


def test_dual_fisheye_round_trip_inside_and_outside_seam():
    fov = math.radians(200)
    erp = _smooth_pattern_erp(128, 256)
    fisheye = _render_dual_fisheye(erp, 128, fov)
    out = spherical.dual_fisheye_to_erp(fisheye, H, W, fov=fov)
    reference = _smooth_pattern_erp(H, W)
    band = spherical.seam_band_mask(H, W, fov=fov)
    assert 0.02 < band.mean() < 0.5
    error = np.abs(out - reference).max(axis=-1)
    assert error[band].max() < 5e-3
    assert error[~band].max() < 5e-3

    # Brighten lens 1: outside the band each lens is used alone, inside it the blend is between.
    offset = 0.2
    shifted = fisheye.copy()
    shifted[1] += offset
    gain = (spherical.dual_fisheye_to_erp(shifted, H, W, fov=fov) - out)[..., 0] / offset
    rays = spherical.erp_rays(H, W)
    np.testing.assert_allclose(gain[~band & (rays[..., 0] > 0)], 0.0, atol=1e-9)
    np.testing.assert_allclose(gain[~band & (rays[..., 0] < 0)], 1.0, atol=1e-9)
    assert np.all((gain[band] > 0) & (gain[band] < 1))
    # the blend is linear in the angle from the forward axis across the band
    angle0 = np.arccos(np.clip(rays[..., 0], -1, 1))
    expected = np.clip(0.5 + (angle0 - math.pi / 2) / spherical.DEFAULT_BLEND_WIDTH, 0, 1)
    np.testing.assert_allclose(gain, expected, atol=1e-9)


def test_dual_fisheye_rejects_blend_wider_than_overlap():
    fisheye = np.zeros((2, 16, 16, 3))
    with pytest.raises(ValueError, match="blend_width"):
        spherical.dual_fisheye_to_erp(
            fisheye, 8, 16, fov=math.radians(190), blend_width=math.radians(15)
        )
    with pytest.raises(ValueError, match=r"\[2, S, S, C\]"):
        spherical.dual_fisheye_to_erp(np.zeros((1, 16, 16, 3)), 8, 16)


def test_jax_jit_matches_numpy():
    erp = _smooth_pattern_erp(H, W).astype(np.float32)
    fisheye = _render_dual_fisheye(erp, 48, spherical.DEFAULT_FISHEYE_FOV).astype(np.float32)

    @jax.jit
    def everything(erp, fisheye, yaw, pitch):
        xp = jnp
        lon, lat = spherical.erp_angles(H, W, xp)
        rays = spherical.erp_rays(H, W, xp)
        u, v = spherical.rays_to_erp_pixels(rays[::3, ::5] * 2.0, H, W, xp)
        fish_dirs, fish_valid = spherical.dual_fisheye_rays(16, xp=xp)
        return dict(
            lon=lon,
            lat=lat,
            rays=rays,
            u=u,
            v=v,
            weights=spherical.erp_latitude_weights(H, xp),
            sampled=spherical.sample_erp(erp, u + 0.3, v - 0.7, xp),
            rotation=spherical.rotation_yaw_pitch(yaw, pitch, xp),
            pinhole=spherical.pinhole_rays(10, 14, 1.2, xp),
            view=spherical.erp_to_perspective(erp, yaw, pitch, 1.2, 10, 14, xp),
            stacked=spherical.stacked_pano(erp, 10, 12, xp=xp),
            fish_dirs=fish_dirs,
            fish_valid=fish_valid,
            dual=spherical.dual_fisheye_to_erp(fisheye, H, W, xp=xp),
            band=spherical.seam_band_mask(H, W, xp=xp),
        )

    got = everything(erp, fisheye, jnp.float32(0.4), jnp.float32(-0.2))
    lon, lat = spherical.erp_angles(H, W)
    rays = spherical.erp_rays(H, W)
    u, v = spherical.rays_to_erp_pixels(rays[::3, ::5] * 2.0, H, W)
    fish_dirs, fish_valid = spherical.dual_fisheye_rays(16)
    want = dict(
        lon=lon,
        lat=lat,
        rays=rays,
        u=u,
        v=v,
        weights=spherical.erp_latitude_weights(H),
        sampled=spherical.sample_erp(erp, u + 0.3, v - 0.7),
        rotation=spherical.rotation_yaw_pitch(0.4, -0.2),
        pinhole=spherical.pinhole_rays(10, 14, 1.2),
        view=spherical.erp_to_perspective(erp, 0.4, -0.2, 1.2, 10, 14),
        stacked=spherical.stacked_pano(erp, 10, 12),
        fish_dirs=fish_dirs,
        fish_valid=fish_valid,
        dual=spherical.dual_fisheye_to_erp(fisheye, H, W),
        band=spherical.seam_band_mask(H, W),
    )
    for key, value in want.items():
        if key == "u":  # float32 may put a column-0 centre at W - ε: compare around the circle
            wrapped = np.mod(np.asarray(got[key]) - value + W / 2, W) - W / 2
            np.testing.assert_allclose(wrapped, 0.0, atol=2e-4, err_msg=key)
        elif value.dtype == bool:
            np.testing.assert_array_equal(np.asarray(got[key]), value, err_msg=key)
        else:
            np.testing.assert_allclose(np.asarray(got[key]), value, atol=2e-4, err_msg=key)
