"""Camera sources: a synthetic dual-fisheye stream of a known scene, read through OpenCV,
reprojected with its calibration and compared with the scene's direct ERP; stale frames refused."""

import math
import time

import cv2
import numpy as np
import pytest

from panovla_jax import embodiment, spherical
from panovla_jax.robot import faults
from panovla_jax.robot.cameras import (
    DualFisheyeCamera,
    FrameGrabber,
    LocalCamera,
    RigCameras,
    load_fisheye_calibration,
    open_capture,
    save_fisheye_calibration,
)
from tests.robot_sim_devices import wait_until

LENS_H, LENS_W = 96, 112
CALIB = [
    {"centre": [57.3, 46.1], "radius": 44.0, "fov_deg": 200.0},
    {
        "centre": [54.2, 49.0],
        "radius": 45.5,
        "fov_deg": 204.0,
        "rotation_rpy_deg": [1.5, -2.0, 3.0],
    },
]


def scene(dirs):
    """RGB [..., 3] in 0..255 of a smooth known scene, as a function of the ray direction."""
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    lon = np.arctan2(y, x)
    return np.stack(
        [128 + 100 * x, 128 + 100 * y, 128 + 60 * np.sin(3 * lon) * (1 - z * z) + 50 * z], -1
    )


def _write_stream(tmp_path, lenses, frames=3):
    """Side-by-side raw frames (lens 0 left) as a PNG sequence OpenCV can capture."""
    halves = []
    for lens in lenses:
        dirs, valid = spherical.calibrated_fisheye_rays(lens, LENS_H, LENS_W)
        halves.append(np.where(valid[..., None], scene(dirs), 0.0))
    rgb = np.clip(np.rint(np.concatenate(halves, axis=1)), 0, 255).astype(np.uint8)
    for i in range(frames):
        cv2.imwrite(str(tmp_path / f"pano_{i:03d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return str(tmp_path / "pano_%03d.png")


def _local_stream(tmp_path, name, colour):
    img = np.full((30, 40, 3), colour, np.uint8)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{name}_{i:03d}.png"), img)
    return str(tmp_path / f"{name}_%03d.png")


def test_calibrated_dual_fisheye_matches_the_direct_erp(tmp_path):
    lenses = load_fisheye_calibration(save_fisheye_calibration(tmp_path / "fisheye.json", CALIB))
    assert lenses[1].fov == pytest.approx(math.radians(204.0))
    pattern = _write_stream(tmp_path, lenses)
    grabber = FrameGrabber("pano", open_capture(pattern, "pano"))
    assert wait_until(lambda: grabber.latest() is not None)
    h = 32
    direct = scene(spherical.erp_rays(h, 2 * h))
    pano = DualFisheyeCamera([grabber], lenses, pano_height=h)
    erp = pano.read().image.astype(np.float64)
    assert erp.shape == (h, 2 * h, 3) and pano.read().image.dtype == np.uint8
    err = np.abs(erp - direct)
    assert err.mean() < 0.6 and np.percentile(err, 99) < 2.0
    # The camera's fast path agrees with the library's calibrated reprojection.
    half = LENS_W
    raw = grabber.latest()[1].astype(np.float32)
    lib = spherical.dual_fisheye_to_erp([raw[:, :half], raw[:, half:]], h, 2 * h, lenses=lenses)
    np.testing.assert_allclose(erp, lib, atol=1.0)
    # The calibration matters: the ideal model of the same frames is far off.
    ideal = spherical.ideal_lenses(LENS_H)
    wrong = DualFisheyeCamera([grabber], ideal, pano_height=h).read().image.astype(np.float64)
    assert np.abs(wrong - direct).mean() > 4 * err.mean()
    grabber.close()


def test_two_device_stream_equals_side_by_side(tmp_path):
    lenses = load_fisheye_calibration(save_fisheye_calibration(tmp_path / "fisheye.json", CALIB))
    pattern = _write_stream(tmp_path, lenses)
    whole = cv2.imread(pattern % 0)
    for k in (0, 1):
        cv2.imwrite(str(tmp_path / f"lens{k}_000.png"), whole[:, k * LENS_W : (k + 1) * LENS_W])
    one = FrameGrabber("pano", open_capture(pattern, "pano"))
    two = [FrameGrabber(f"pano{k}", open_capture(str(tmp_path / f"lens{k}_%03d.png"), "pano"))
           for k in (0, 1)]  # fmt: skip
    assert wait_until(lambda: one.latest() is not None and all(g.latest() is not None for g in two))
    a = DualFisheyeCamera([one], lenses, 16).read().image
    b = DualFisheyeCamera(two, lenses, 16).read().image
    np.testing.assert_array_equal(a, b)


def test_rig_cameras_read_and_refuse_stale_frames(tmp_path):
    lenses = load_fisheye_calibration(save_fisheye_calibration(tmp_path / "fisheye.json", CALIB))
    pano = DualFisheyeCamera(
        [FrameGrabber("pano", open_capture(_write_stream(tmp_path, lenses), "pano"))], lenses, 16
    )
    colours = {"front": (255, 0, 0), "left_wrist": (0, 255, 0), "right_wrist": (0, 0, 255)}
    local = {
        name: LocalCamera(
            FrameGrabber(name, open_capture(_local_stream(tmp_path, name, c), name)), (24, 32)
        )
        for name, c in colours.items()
    }
    rig = RigCameras(pano, local, max_age=5.0)
    # Every grabber, the panorama's too: under load its first frame can come after the others'.
    grabbers = [*pano.grabbers, *(c.grabber for c in local.values())]
    assert wait_until(lambda: all(g.latest() is not None for g in grabbers), timeout=10.0)
    frames = rig.read()
    assert set(frames) == set(embodiment.LOCAL_CAMERAS) | {embodiment.PANO_CAMERA}
    assert frames["pano"].shape == (16, 32, 3)
    assert frames["front"].shape == (24, 32, 3)
    # OpenCV delivers BGR; the source hands out RGB. The file's pixel (255, 0, 0) is BGR blue.
    np.testing.assert_array_equal(frames["front"][0, 0], [0, 0, 255])
    # The sequences have ended: their newest frames age past a tight bound and are refused.
    assert wait_until(lambda: all(c.grabber.ended for c in local.values()))
    time.sleep(0.06)
    rig.max_age = 0.05
    with pytest.raises(faults.StaleDataError, match=r"camera '\w+': newest frame is .* old"):
        rig.read()
    rig.close()


def test_calibration_file_errors_name_file_and_field(tmp_path):
    bad = [dict(CALIB[0], radius=-1.0), CALIB[1]]
    path = save_fisheye_calibration(tmp_path / "bad.json", bad)
    with pytest.raises(faults.DeviceConfigError, match=r"bad.json: lenses\[0\] field 'radius'"):
        load_fisheye_calibration(path)
    path.write_text('{"format": "panovla-dual-fisheye", "version": 1, "lenses": [{}]}')
    with pytest.raises(faults.DeviceConfigError, match="must list 2 lenses"):
        load_fisheye_calibration(path)
    with pytest.raises(faults.DeviceConfigError, match="does not exist"):
        load_fisheye_calibration(tmp_path / "missing.json")
    with pytest.raises(faults.RobotFault, match="camera 'front': cannot open video source"):
        open_capture(str(tmp_path / "nothing_%03d.png"), "front")


def test_ideal_calibration_reproduces_the_ideal_reprojection():
    rng = np.random.default_rng(0)
    fisheye = rng.uniform(0, 255, (2, 48, 48, 3)).astype(np.float32)
    a = spherical.dual_fisheye_to_erp(fisheye, 24, 48)
    b = spherical.dual_fisheye_to_erp(fisheye, 24, 48, lenses=spherical.ideal_lenses(48))
    np.testing.assert_allclose(a, b, atol=1e-3)
