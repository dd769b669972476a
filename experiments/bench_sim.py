"""Simulator throughput: MJX physics env-steps/s and ray-cast camera frames/s against batch size.

    python -m experiments.bench_sim [--batch 1 4 16 ...] [--steps N] [--out FILE.json]
        [--task move_pen] [--local-size 224] [--pano-height 256] [--fisheye 0]
        [--compare-mjx-ray] [--tile N ... [--max-candidates K ...] [--spill-tiles F ...]]

For each batch size n it measures, on the current JAX backend:

- physics: ``n * steps / time`` of a jitted batched 25 Hz control step (10 physics substeps)
  with random actions near the home pose; the task env ``sim.env.Env`` if it builds, else the
  robot alone on a floor;
- render: camera sets per second (one set = the three local pinhole views at
  ``local-size``² plus the ERP panorama at ``pano-height`` × 2·``pano-height``, plus a dual
  fisheye of side ``--fisheye`` if non-zero) from the batched state, and the rays/s that is;
- step+render: env steps/s when every step also renders all cameras (the closed-loop figure).

With ``--tile N`` it also times a tile-culled renderer (``Renderer(tile=N,
max_candidates=K, spill_tiles=F)``, for every N, K and F given) on the same batched state,
beside the full one: camera sets/s, rays/s, the speedup, whether its images equal the full
render's, whether more tiles overflowed than F (then the culled render fell back to the full
cast, so its time includes both), the candidates per tile of each geom type (mean and max over
tiles, per camera) for choosing K, and the most tiles over K of one camera and type in one env
for choosing F.

With ``--compare-mjx-ray`` it also times ``vmap(mjx.ray)`` over the ERP's rays of one env
against this renderer's caster on the same rays. Prints a table and writes JSON with the
backend, device, date and versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from tqdm import tqdm

from panovla_jax import embodiment
from panovla_jax.robot import mjcf
from sim.render import CameraSpec, Renderer


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    batches: tuple[int, ...]  # batch sizes (number of envs) to measure
    steps: int  # timed iterations per measurement (after one warm-up/compile call)
    task: str  # sim.env task to step; "robot" = the robot alone on a floor
    local_size: int  # side of the three square local views (pixels)
    pano_height: int  # ERP height H (the ERP is H x 2H)
    fisheye: int  # side S of a dual-fisheye frame [2, S, S] to render as well; 0 = none
    compare_mjx_ray: bool  # also time vmap(mjx.ray) on one env's ERP rays
    seed: int  # rng seed of the env resets and random actions
    tiles: tuple[int, ...] = ()  # also time Renderer(tile=N) for each N beside the full render
    max_candidates: tuple[int, ...] = (16,)  # K of the culled renderers, each with each N
    spill_tiles: tuple[int, ...] = (32,)  # F of the culled renderers, each with each N and K


def _parse(argv) -> BenchConfig:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_sim", description=__doc__)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--task", default="move_pen", help='a sim.tasks name, or "robot"')
    p.add_argument("--local-size", type=int, default=224)
    p.add_argument("--pano-height", type=int, default=256)
    p.add_argument("--fisheye", type=int, default=0)
    p.add_argument("--compare-mjx-ray", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tile", type=int, nargs="+", default=[], help="also time Renderer(tile=N)")
    p.add_argument(
        "--max-candidates", type=int, nargs="+", default=[16], help="K of the --tile renderers"
    )
    p.add_argument(
        "--spill-tiles",
        type=int,
        nargs="+",
        default=[32],
        help="F of the --tile renderers: overflowing tiles cast in full in place",
    )
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    if any(b < 1 for b in args.batch) or args.steps < 1:
        p.error(f"--batch values and --steps must be >= 1 (got {args.batch}, {args.steps})")
    if args.local_size < 1 or args.pano_height < 1 or args.fisheye < 0:
        p.error("--local-size and --pano-height must be >= 1, --fisheye >= 0")
    if any(v < 1 for v in args.tile + args.max_candidates):
        p.error("--tile and --max-candidates values must be >= 1")
    if any(v < 0 for v in args.spill_tiles):
        p.error("--spill-tiles values must be >= 0")
    cfg = BenchConfig(
        batches=tuple(args.batch),
        steps=args.steps,
        task=args.task,
        local_size=args.local_size,
        pano_height=args.pano_height,
        fisheye=args.fisheye,
        compare_mjx_ray=args.compare_mjx_ray,
        seed=args.seed,
        tiles=tuple(args.tile),
        max_candidates=tuple(args.max_candidates),
        spill_tiles=tuple(args.spill_tiles),
    )
    return cfg, args.out


def _cameras(cfg: BenchConfig) -> list[CameraSpec]:
    cams = [
        CameraSpec(name, "pinhole", cfg.local_size, cfg.local_size)
        for name in embodiment.LOCAL_CAMERAS
    ]
    cams.append(CameraSpec(embodiment.PANO_CAMERA, "erp", cfg.pano_height, 2 * cfg.pano_height))
    if cfg.fisheye:
        cams.append(
            CameraSpec(
                "pano_fisheye",
                "dual_fisheye",
                cfg.fisheye,
                cfg.fisheye,
                frame=embodiment.PANO_CAMERA,
            )
        )
    return cams


def _rays_per_set(cams) -> int:
    per = {"pinhole": 1, "erp": 1, "dual_fisheye": 2}
    return sum(per[c.kind] * c.height * c.width for c in cams)


class _RobotScene:
    """Fallback: the robot alone on a floor, stepped with the same action semantics."""

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.mj_model = mjcf.robot_model()
        self.mjx_model = mjx.put_model(self.mj_model)
        m = self.mj_model
        self._arm = np.array([m.actuator(n).id for n in embodiment.ARM_JOINTS])
        self._grip = np.array([m.actuator(n).id for n in embodiment.GRIPPER_ACTUATORS])
        self._base = np.array([m.actuator(n).id for n in embodiment.BASE_ACTUATORS])
        self._yaw = m.joint("base_yaw").qposadr[0]
        self._qpos0 = jnp.asarray(mjcf.home_qpos(m), jnp.float32)
        self._ctrl0 = jnp.asarray(mjcf.home_ctrl(m), jnp.float32)

    def reset(self, rng):
        del rng
        data = mjx.make_data(self.mjx_model).replace(qpos=self._qpos0, ctrl=self._ctrl0)
        data = mjx.forward(self.mjx_model, data)
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (self.num_envs,) + x.shape), data)

    def step(self, data, action):
        def one(d, a):
            yaw = d.qpos[self._yaw]
            c, s = jnp.cos(yaw), jnp.sin(yaw)
            v = a[embodiment.ACTION.base]
            world = jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
            ctrl = d.ctrl.at[self._arm].set(a[embodiment.ACTION.arm])
            ctrl = ctrl.at[self._grip].set(a[embodiment.ACTION.gripper]).at[self._base].set(world)
            d = d.replace(ctrl=ctrl)
            return jax.lax.fori_loop(
                0, mjcf.CONTROL_SUBSTEPS, lambda _, x: mjx.step(self.mjx_model, x), d
            )

        return jax.vmap(one)(data, action)

    @staticmethod
    def physics_data(state):
        return state


def _make_env(cfg: BenchConfig, num_envs: int, render: bool):
    """(env, data_of(state)); the task env if it builds, else the robot alone."""
    if cfg.task != "robot":
        from sim.env import Env

        env = Env(
            cfg.task,
            num_envs=num_envs,
            render=render,
            image_size=cfg.local_size,
            pano_height=cfg.pano_height,
        )
        return env, lambda state: state.data
    if render:
        raise ValueError("step+render needs a task env")
    return _RobotScene(num_envs), lambda state: state


def _random_actions(key, num_envs):
    """Actions [n, 17]: arm targets near home, random grippers, slow base motion."""
    k1, k2, k3 = jax.random.split(key, 3)
    arm = jnp.asarray(embodiment.ARM_HOME) + 0.2 * jax.random.normal(k1, (num_envs, 12))
    grip = jax.random.bernoulli(k2, 0.5, (num_envs, 2)).astype(jnp.float32)
    base = 0.3 * jax.random.uniform(k3, (num_envs, 3), minval=-1.0, maxval=1.0)
    action = jnp.concatenate([arm, grip, base], axis=1)
    return jnp.clip(action, embodiment.ACTION_LOWER, embodiment.ACTION_UPPER)


def _time(fn, *args, steps):
    """(compile+first-call seconds, seconds per call) of a jitted fn."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        out = fn(*args)
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t0) / steps


def _time_steps(step, state, actions, steps, *, with_images=False):
    """Like _time but feeding the state back (a real rollout). With ``with_images`` the step
    returns (state, images) and only the state is fed back."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(step(state, actions[0]))
    first = time.perf_counter() - t0
    state = out[0] if with_images else out
    t0 = time.perf_counter()
    for i in range(steps):
        out = step(state, actions[i % len(actions)])
        state = out[0] if with_images else out
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t0) / steps


def bench_batch(cfg: BenchConfig, n: int, progress) -> dict:
    key = jax.random.key(cfg.seed)
    k_reset, k_act = jax.random.split(key)
    actions = jax.vmap(lambda k: _random_actions(k, n))(jax.random.split(k_act, 4))
    row: dict = {"batch": n}
    used_task = cfg.task

    try:
        env, data_of = _make_env(cfg, n, render=False)
    except Exception as err:  # the task env is another module's; fall back, say so
        print(f"[bench_sim] task env {cfg.task!r} failed ({err!r}); using the robot alone")
        used_task = "robot"
        env, data_of = _make_env(dataclasses.replace(cfg, task="robot"), n, render=False)
    row["scene"] = used_task
    state = jax.jit(env.reset)(k_reset)
    step = jax.jit(env.step)
    first, per = _time_steps(step, state, actions, cfg.steps)
    row["physics_compile_s"] = first
    row["physics_env_steps_per_s"] = n / per
    progress.update(1)

    cams = _cameras(cfg)
    geom_class = env.sim.geom_class if used_task != "robot" else None
    renderer = Renderer(env.mj_model, cams, geom_class=geom_class)
    render = jax.jit(renderer.render_batch)
    data = data_of(state)
    first, per = _time(render, data, steps=cfg.steps)
    row["render_compile_s"] = first
    row["render_sets_per_s"] = n / per
    row["render_rays_per_s"] = n * _rays_per_set(cams) / per
    row["drawn_geoms"] = renderer.num_geoms
    if cfg.tiles:
        row["culled"] = [
            bench_culled(cfg, tile, k, f, env.mj_model, cams, geom_class, render, data)
            for tile in cfg.tiles
            for k in cfg.max_candidates
            for f in cfg.spill_tiles
        ]
    progress.update(1)

    @jax.jit
    def step_render(state, action):
        state = env.step(state, action)
        return state, renderer.render_batch(data_of(state))

    first, per = _time_steps(step_render, state, actions, cfg.steps, with_images=True)
    row["step_render_compile_s"] = first
    row["step_render_env_steps_per_s"] = n / per
    progress.update(1)
    return row


def bench_culled(cfg: BenchConfig, tile, k, f, mj_model, cams, geom_class, render_full, data):
    """Renderer(tile, max_candidates=k, spill_tiles=f) timed on the batched ``data`` beside the
    full one (``render_full``, jitted), its images compared with the full render's."""
    n = jax.tree.leaves(data)[0].shape[0]
    culled = Renderer(
        mj_model, cams, geom_class=geom_class, tile=tile, max_candidates=k, spill_tiles=f
    )
    render = jax.jit(culled.render_batch_with_stats)
    first, per = _time(render, data, steps=cfg.steps)
    # The full render again, right after: on a shared machine the two times then see the same
    # load, so the speedup compares like with like.
    _, full_s = _time(render_full, data, steps=cfg.steps)
    images, overflow = render(data)
    images, reference = jax.tree.map(np.asarray, (images, render_full(data)))
    # XLA may round a depth differently in another program (one ulp), so say how far apart.
    differ = {"rgb": 0, "seg": 0, "depth": 0}
    depth_rel = 0.0
    for cam, ref in reference.items():
        got = images[cam]
        differ["rgb"] += int(np.any(got["rgb"] != ref["rgb"], axis=-1).sum())
        differ["seg"] += int((got["seg"] != ref["seg"]).sum())
        differ["depth"] += int((got["depth"] != ref["depth"]).sum())
        rel = np.abs(got["depth"] - ref["depth"]) / np.maximum(ref["depth"], 1e-30)
        depth_rel = max(depth_rel, float(rel.max()))
    counts = jax.jit(jax.vmap(culled.candidate_counts))(data)
    return {
        "tile": tile,
        "max_candidates": k,
        "spill_tiles": f,
        "compile_s": first,
        "sets_per_s": n / per,
        "rays_per_s": n * _rays_per_set(cams) / per,
        "full_sets_per_s": n / full_s,
        "full_rays_per_s": n * _rays_per_set(cams) / full_s,
        "speedup": full_s / per,
        "equal": not any(differ.values()),  # bitwise
        "pixels_differing": differ,  # per output, over the batch's cameras
        "depth_max_rel_diff": depth_rel,
        "overflow": bool(overflow),
        # {camera: {geom type: [mean, max] candidates per tile over the batch's tiles}}
        "candidates": {
            cam: {t: [float(jnp.mean(c)), int(jnp.max(c))] for t, c in per_type.items()}
            for cam, per_type in counts.items()
        },
        # {camera: {geom type: most tiles over K in one env}}: F must be at least this
        "tiles_over_k": {
            cam: {t: int(jnp.max(jnp.sum(c > k, axis=-1))) for t, c in per_type.items()}
            for cam, per_type in counts.items()
        },
    }


def compare_mjx_ray(cfg: BenchConfig) -> dict:
    """Rays/s of vmap(mjx.ray) and of this renderer's caster on one env's ERP rays."""
    model = mjcf.robot_model()
    data = mujoco.MjData(model)
    data.qpos[:] = mjcf.home_qpos(model)
    mujoco.mj_forward(model, data)
    mx, dx = mjx.put_model(model), mjx.put_data(model, data)
    h = cfg.pano_height
    renderer = Renderer(model, [CameraSpec(embodiment.PANO_CAMERA, "erp", h, 2 * h)])
    from panovla_jax import spherical

    cam = model.camera(embodiment.PANO_CAMERA).id
    mat = data.cam_xmat[cam].reshape(3, 3)
    dirs = jnp.asarray(spherical.erp_rays(h, 2 * h).reshape(-1, 3) @ mat.T, jnp.float32)
    pnt = jnp.asarray(data.cam_xpos[cam], jnp.float32)
    mjx_ray = jax.jit(jax.vmap(lambda v: mjx.ray(mx, dx, pnt, v)))
    ids = renderer.geom_ids
    xpos = jnp.asarray(data.geom_xpos[ids], jnp.float32)
    xmat = jnp.asarray(data.geom_xmat.reshape(-1, 3, 3)[ids], jnp.float32)
    ours = jax.jit(lambda d: renderer.cast(pnt, d, xpos, xmat))
    _, t_mjx = _time(mjx_ray, dirs, steps=cfg.steps)
    _, t_ours = _time(ours, dirs, steps=cfg.steps)
    return {
        "rays": int(dirs.shape[0]),
        "geoms": int(model.ngeom),
        "mjx_ray_rays_per_s": dirs.shape[0] / t_mjx,
        "renderer_cast_rays_per_s": dirs.shape[0] / t_ours,
    }


def _device() -> str:
    dev = jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', '')}"


def main(argv=None) -> int:
    cfg, out_path = _parse(sys.argv[1:] if argv is None else argv)
    print(f"[bench_sim] backend {jax.default_backend()} ({_device()}), config {cfg}")
    rows = []
    with tqdm(total=3 * len(cfg.batches), desc="bench_sim") as progress:
        for n in cfg.batches:
            rows.append(bench_batch(cfg, n, progress))
            tqdm.write(f"[bench_sim] {json.dumps(rows[-1])}")
    comparison = compare_mjx_ray(cfg) if cfg.compare_mjx_ray else None

    header = (
        f"{'batch':>6} {'scene':>10} {'physics steps/s':>16} {'render sets/s':>14} "
        f"{'Mrays/s':>9} {'step+render steps/s':>20}"
    )
    print(header)
    for r in rows:
        print(
            f"{r['batch']:>6} {r['scene']:>10} {r['physics_env_steps_per_s']:>16.1f} "
            f"{r['render_sets_per_s']:>14.1f} {r['render_rays_per_s'] / 1e6:>9.2f} "
            f"{r['step_render_env_steps_per_s']:>20.1f}"
        )
    for r in rows:
        for c in r.get("culled", []):
            print(
                f"batch {r['batch']}: tile {c['tile']} K {c['max_candidates']} "
                f"F {c['spill_tiles']}: "
                f"{c['sets_per_s']:.1f} sets/s, {c['rays_per_s'] / 1e6:.2f} Mrays/s "
                f"(full {c['full_sets_per_s']:.1f} sets/s, {c['full_rays_per_s'] / 1e6:.2f} "
                f"Mrays/s), speedup {c['speedup']:.2f}x, "
                f"equal {c['equal']} (pixels differing {c['pixels_differing']}, depth max rel "
                f"{c['depth_max_rel_diff']:.1e}), overflow {c['overflow']}"
            )
            for cam, per_type in c["candidates"].items():
                text = ", ".join(f"{t} {m:.2f}/{x}" for t, (m, x) in per_type.items())
                print(f"    candidates per tile (mean/max) {cam}: {text}")
            for cam, per_type in c["tiles_over_k"].items():
                text = ", ".join(f"{t} {n}" for t, n in per_type.items())
                print(f"    most tiles over K in one env {cam}: {text}")
    if comparison:
        print(
            f"ERP {comparison['rays']} rays, {comparison['geoms']} geoms: vmap(mjx.ray) "
            f"{comparison['mjx_ray_rays_per_s'] / 1e6:.2f} Mrays/s, renderer cast "
            f"{comparison['renderer_cast_rays_per_s'] / 1e6:.2f} Mrays/s"
        )
    result = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "backend": jax.default_backend(),
        "device": _device(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "config": dataclasses.asdict(cfg),
        "rays_per_set": _rays_per_set(_cameras(cfg)),
        "results": rows,
        "mjx_ray_comparison": comparison,
    }
    if out_path:
        with open(out_path, "w") as f:
            json.dump(result, f, indent=2)
        print(f"[bench_sim] wrote {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
