"""Synthetic episodes with the real layout, for tests, benchmarks and CLI smoke runs.

The arm follows smooth sinusoids inside the joint ranges, targets lead the state by a few frames,
grippers switch once, the base drives a slow arc, and the images are smooth colour ramps that
move with time (so JPEG behaves as on camera images rather than on noise).
"""

from __future__ import annotations

import numpy as np

from data_pipeline.schema import Episode
from panovla_jax import embodiment


def synthetic_episode(
    rng: np.random.Generator,
    *,
    num_frames: int = 40,  # t
    image_size: tuple[int, int] = (32, 32),  # local views (h, w)
    pano_height: int = 16,  # ERP is [pano_height, 2 * pano_height]
    cameras: tuple[str, ...] = embodiment.LOCAL_CAMERAS,
    task: str = "move_pen",
    extras: bool = False,  # add pano_depth [t, H, 2H] float32 and pano_seg [t, H, 2H] uint8
) -> Episode:
    t = np.arange(num_frames)
    phase = rng.uniform(0, 2 * np.pi, size=12)
    lo, hi = embodiment.ARM_JOINT_LOWER, embodiment.ARM_JOINT_UPPER
    mid, amp = (lo + hi) / 2, (hi - lo) / 4
    arm = mid + amp * np.sin(0.05 * t[:, None] + phase)  # [t, 12]
    lead = mid + amp * np.sin(0.05 * (t[:, None] + 3) + phase)

    state = np.zeros((num_frames, embodiment.STATE_DIM), np.float32)
    action = np.zeros((num_frames, embodiment.ACTION_DIM), np.float32)
    state[:, embodiment.STATE.arm] = arm
    action[:, embodiment.ACTION.arm] = lead
    switch = rng.integers(1, max(2, num_frames))
    grip = (t >= switch).astype(np.float32)[:, None].repeat(2, axis=1)
    action[:, embodiment.ACTION.gripper] = grip
    state[:, embodiment.STATE.gripper] = np.roll(grip, 1, axis=0) * (t[:, None] > 0)
    vel = np.stack([0.2 + 0.0 * t, 0.05 * np.sin(0.1 * t), 0.1 + 0.0 * t], axis=1)
    action[:, embodiment.ACTION.base] = vel
    theta = np.cumsum(vel[:, 2]) * embodiment.CONTROL_DT
    state[:, embodiment.STATE.base] = np.stack(
        [np.cumsum(vel[:, 0] * np.cos(theta)), np.cumsum(vel[:, 0] * np.sin(theta)), theta], 1
    ) * [embodiment.CONTROL_DT, embodiment.CONTROL_DT, 1.0]

    def frames(h, w, seed):
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        base = rng.uniform(0, 255, size=3).astype(np.float32) + seed
        out = np.empty((num_frames, h, w, 3), np.uint8)
        for i in range(num_frames):
            r = base[0] + 100 * np.sin((xx + 2 * i) / w * np.pi)
            g = base[1] + 100 * np.cos((yy + i) / h * np.pi)
            b = base[2] + 60 * np.sin((xx + yy) / (h + w) * 2 * np.pi)
            out[i] = np.clip(np.stack([r, g, b], -1), 0, 255)
        return out

    h, w = image_size
    ep_extras = {}
    if extras:
        ep_extras["pano_depth"] = rng.uniform(0.3, 8.0, (num_frames, pano_height, 2 * pano_height))
        ep_extras["pano_depth"] = ep_extras["pano_depth"].astype(np.float32)
        ep_extras["pano_seg"] = rng.integers(0, 20, (num_frames, pano_height, 2 * pano_height))
        ep_extras["pano_seg"] = ep_extras["pano_seg"].astype(np.uint8)
    stages = ("reach", "grasp", "place")
    return Episode(
        images={c: frames(h, w, 10 * k) for k, c in enumerate(cameras)},
        pano=frames(pano_height, 2 * pano_height, 77),
        state=state,
        action=action,
        timestamp=t.astype(np.float64) * embodiment.CONTROL_DT,
        instruction=f"please {task.replace('_', ' ')} to the {rng.choice(['left', 'right'])}",
        task=task,
        spatial_setting=str(rng.choice(["front", "left", "right", "both"])),
        stages=stages,
        stage_frames=(int(switch) - 1, int(switch), -1),
        extras=ep_extras,
    )
