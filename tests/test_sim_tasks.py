"""Task registry, layouts per spatial setting, and stage latching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim import metrics, scene
from sim.tasks import TASKS, get_task, move_block, move_pen, open_curtain, wipe_table
from sim.tasks.base import SceneIndex, build_model, latch_stages, layout_structure

# The paper's Table "Task taxonomy".
PAPER_SETTINGS = {
    "move_pen": ("front", "left", "right"),
    "move_block": ("left", "right", "both"),
    "open_curtain": ("left", "right"),
    "wipe_table": ("long_table",),
}
# Half the front camera's horizontal field of view (square images, fovy 70 deg).
FRONT_HALF_FOV = np.radians(35.0)
N_LAYOUTS = 64


_SAMPLERS = {}


def _layouts(task, setting: str):
    """N_LAYOUTS layouts of one setting (one compiled sampler per task)."""
    if task.name not in _SAMPLERS:
        _SAMPLERS[task.name] = jax.jit(jax.vmap(task.sample_layout, in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(7), N_LAYOUTS)
    lay = _SAMPLERS[task.name](keys, jnp.int32(task.setting_index(setting)))
    return jax.tree.map(np.asarray, lay)


def _bearing(base, xy):
    """Angle of world points xy [n, 2] from the robot's heading at base [n, 3]."""
    d = xy - base[:, :2]
    ang = np.arctan2(d[:, 1], d[:, 0]) - base[:, 2]
    return np.abs((ang + np.pi) % (2 * np.pi) - np.pi)


def test_registry_and_settings():
    assert set(TASKS) == set(PAPER_SETTINGS)
    for name, settings in PAPER_SETTINGS.items():
        task = get_task(name)
        assert task.name == name and task.settings == settings
        assert len(set(task.stages)) == len(task.stages) >= 3
        for s in settings:
            assert task.instruction(s).strip()
        with pytest.raises(ValueError, match="known"):
            task.setting_index("upside_down")
    with pytest.raises(KeyError, match="move_pen"):
        get_task("fold_laundry")


def test_latch_stages_independent_by_default_and_sticky():
    """The paper's crediting: a later stage done while an earlier one is not still counts."""
    prev = np.zeros(3, bool)
    out = latch_stages(prev, [False, False, True])
    assert out.tolist() == [False, False, True]
    # Once complete a stage stays complete, whatever its condition does.
    out = latch_stages(out, [True, False, False])
    assert out.tolist() == [True, False, True]
    out = latch_stages(out, [False, True, False])
    assert out.tolist() == [True, True, True]
    # The jnp version agrees.
    j = latch_stages(jnp.array([False, False, True]), [jnp.bool_(False), True, False], jnp)
    assert np.asarray(j).tolist() == [False, True, True]


def test_latch_stages_in_order_option():
    prev = np.zeros(3, bool)
    # Stage 2's condition alone completes nothing: stages complete in order.
    out = latch_stages(prev, [False, False, True], in_order=True)
    assert not out.any()
    # Stages 0 and 1 complete in the same step.
    out = latch_stages(out, [True, True, False], in_order=True)
    assert out.tolist() == [True, True, False]
    out = latch_stages(out, [False, False, True], in_order=True)
    assert out.tolist() == [True, True, True]
    j = latch_stages(
        jnp.array([True, False, False]), [jnp.bool_(False), True, True], jnp, in_order=True
    )
    assert np.asarray(j).tolist() == [True, True, True]


def test_metrics_final_stage_can_exceed_sr_with_independent_stages():
    """Hand-made trials: with stages credited on their own, the last stage's completion, the
    cumulative line and SR differ, as in the paper's Wipe Table figure."""
    flags = [[False, False, True], [True, False, False], [False, True, True]]
    raw = np.zeros(3, bool)
    trials = []
    for f in flags:
        trials.append(latch_stages(raw, f))
    r = metrics.evaluate(np.stack(trials), ("a", "b", "c"))
    assert r.stage_rate == pytest.approx((1 / 3, 1 / 3, 2 / 3))
    assert r.cumulative == pytest.approx((1 / 3, 0.0, 0.0))
    assert r.sr == 0.0 and r.scr == pytest.approx(4 / 9)
    in_order = np.stack([latch_stages(raw, f, in_order=True) for f in flags])
    assert metrics.evaluate(in_order, ("a", "b", "c")).stage_rate == pytest.approx((1 / 3, 0, 0))


def test_wipe_table_six_stages_credited_on_their_own():
    """Wipe Table: returning the cloth is two stages, neither credited by the cloth lying at
    its start before it was ever carried away; a wipe can count before a missed grasp flag."""
    task = get_task("wipe_table")
    assert task.stages == (
        "grasp_cloth", "wipe_stain_1", "wipe_stain_2", "wipe_stain_3",
        "bring_back_cloth", "release_cloth",
    )  # fmt: skip
    layout = jax.tree.map(np.asarray, task.sample_layout(jax.random.key(0), jnp.int32(0)))
    start = np.asarray(layout["aux"]["cloth_start"], np.float64)
    far = np.array([[5.0, 5.0, 5.0]] * 2)

    def view(cloth, tcp=far, grip=(0.0, 0.0)):
        return {
            "body_pos": {"cloth": np.asarray(cloth, np.float64)},
            "body_quat": {},
            "joint": {},
            "tcp": dict(zip(("left", "right"), tcp)),
            "grip": dict(zip(("left", "right"), grip)),
            "base": np.zeros(3),
        }

    def step(stages, memory, v):
        memory = task.update_memory(memory, v, layout)
        return task.stage_flags(stages, v, memory, layout), memory

    stages, memory = np.zeros(6, bool), task.init_memory(layout)
    # At rest where it started, free: nothing is credited.
    stages, memory = step(stages, memory, view(start))
    assert not stages.any()
    # Held flat on the table (never lifted 2 cm) over stain 2: that wipe counts, grasp does not.
    s2 = np.asarray(layout["mocap"]["stain_2"], np.float64)
    on = np.array([s2[0], s2[1], start[2]])
    stages, memory = step(stages, memory, view(on, tcp=np.array([on, far[1]]), grip=(1.0, 0.0)))
    assert stages.tolist() == [False, False, True, False, False, False]
    # Carried back over the start (held): brought back; then let go there: released.
    back = view(start, tcp=np.array([start, far[1]]), grip=(1.0, 0.0))
    stages, memory = step(stages, memory, back)
    assert stages[4] and not stages[5]
    stages, memory = step(stages, memory, view(start))
    assert stages.tolist() == [False, False, True, False, True, True]
    assert wipe_table.AWAY_DISTANCE < np.linalg.norm(s2[:2] - start[:2])


@pytest.mark.parametrize("name", list(TASKS))
def test_model_names_and_layout_structure(name):
    task = get_task(name)
    model = build_model(task)
    index = SceneIndex.build(model, task, layout_structure(task))
    assert set(index.body) == set(task.tracked_bodies)
    classes = scene.geom_classes(model)
    assert classes.shape == (model.ngeom,)
    # Every task geom carries a class other than the robot's.
    named = [model.geom(i).name.split(".")[0] for i in range(model.ngeom)]
    for i, prefix in enumerate(named):
        if prefix in scene.SEG_ID:
            assert classes[i] == scene.SEG_ID[prefix]
    assert (classes == scene.SEG_ID["robot"]).sum() > 10


def test_move_pen_layouts():
    task = get_task("move_pen")
    for s, yaw, edge in zip(task.settings, scene.ARENA_YAW, scene.ARENA_EDGE):
        lay = _layouts(task, s)
        pen = lay["qpos"]["pen_free"][:, :3]
        tray = lay["qpos"]["pen_holder_free"][:, :3]
        # Both on the setting's table, at least 20 cm apart.
        facing = np.stack([np.cos(yaw), np.sin(yaw)])
        assert np.all(pen[:, :2] @ facing > edge)
        assert np.all(tray[:, :2] @ facing > edge)
        assert np.all(np.linalg.norm(pen[:, :2] - tray[:, :2], axis=1) > 0.19)
        np.testing.assert_allclose(pen[:, 2], scene.TABLE_HEIGHT + move_pen.PEN_HALF[2], atol=1e-6)
        bearing = _bearing(lay["base"], pen[:, :2])
        if s == "front":
            assert np.mean(bearing < FRONT_HALF_FOV) > 0.5
        else:
            # Side tables: the pen starts outside the front camera's view.
            assert np.all(bearing > FRONT_HALF_FOV)


def test_move_block_layouts():
    task = get_task("move_block")
    for s in task.settings:
        lay = _layouts(task, s)
        a = lay["qpos"]["block_a_free"][:, :2]
        b = lay["qpos"]["block_b_free"][:, :2]
        side_a, side_b = np.sign(a[:, 1]), np.sign(b[:, 1])
        expect = {"left": (1, 1), "right": (-1, -1), "both": (1, -1)}[s]
        assert np.all(side_a == expect[0]) and np.all(side_b == expect[1])
        if expect[0] == expect[1]:
            assert np.all(np.linalg.norm(a - b, axis=1) > 0.14)
        for xy in (a, b):
            assert np.all(np.abs(xy[:, 1]) > scene.ARENA_EDGE[1])
            assert np.all(_bearing(lay["base"], xy) > FRONT_HALF_FOV)
        area = lay["mocap"]["target_area"]
        assert np.all(area[:, 0] > scene.ARENA_EDGE[0])


def test_open_curtain_layouts():
    task = get_task("open_curtain")
    window = np.array([open_curtain.WALL_X, 0.0])
    for s in task.settings:
        lay = _layouts(task, s)
        base = lay["base"]
        bearing = _bearing(base, np.broadcast_to(window, (N_LAYOUTS, 2)))
        assert np.all(bearing > FRONT_HALF_FOV)
        # The window is on the robot's left (setting "left") or right ("right").
        d = window - base[:, :2]
        left_of_robot = -np.sin(base[:, 2]) * d[:, 0] + np.cos(base[:, 2]) * d[:, 1] > 0
        assert np.all(left_of_robot == (s == "left"))
        for j in open_curtain.JOINTS:
            assert np.all(np.abs(lay["qpos"][j]) < 0.05)


def test_wipe_table_layouts():
    task = get_task("wipe_table")
    lay = _layouts(task, "long_table")
    cloth = lay["aux"]["cloth_start"]
    stains = np.stack([lay["mocap"][s] for s in wipe_table.STAINS], axis=1)  # [n, 3, 3]
    dist = np.abs(stains[..., 0] - cloth[:, None, 0])
    # Stains are numbered by distance from the cloth and spread along the table.
    assert np.all(np.diff(dist, axis=1) > 0.3)
    assert np.all(np.abs(stains[..., 0]) < wipe_table.TABLE.half_xy[0] - wipe_table.STAIN_HALF)
    # The cloth starts at either end; the robot faces anywhere.
    assert 0 < np.mean(cloth[:, 0] > 0) < 1
    assert np.mean(_bearing(lay["base"], cloth[:, :2]) > FRONT_HALF_FOV) > 0.5


def test_layouts_depend_on_the_key_only():
    task = get_task("move_block")
    f = jax.jit(task.sample_layout)
    a = f(jax.random.key(1), jnp.int32(2))
    b = f(jax.random.key(1), jnp.int32(2))
    c = f(jax.random.key(2), jnp.int32(2))
    same = jax.tree.map(lambda x, y: bool(jnp.all(x == y)), a, b)
    assert all(jax.tree.leaves(same))
    assert not np.allclose(a["qpos"]["block_a_free"], c["qpos"]["block_a_free"])


def test_move_block_stage_counting_is_order_free():
    task = get_task("move_block")
    rest = scene.TABLE_HEIGHT + move_block.BLOCK_HALF
    area = np.array([0.85, 0.0, scene.TABLE_HEIGHT])
    layout = {"aux": {"block_rest_z": rest}}

    def view(a, b):
        return {
            "body_pos": {"block_a": np.array(a), "block_b": np.array(b), "target_area": area},
            "tcp": {"left": np.full(3, 9.0), "right": np.full(3, 9.0)},
            "grip": {"left": 0.0, "right": 0.0},
        }

    on_side = [0.1, 0.9, rest]
    lifted = [0.1, 0.9, rest + 0.1]
    placed = [0.85, 0.05, rest]
    # Block b first, then block a: the count-based stages do not care which goes first.
    assert [bool(c) for c in task.conditions(view(on_side, lifted), {}, layout)] == [
        True, False, False, False,
    ]  # fmt: skip
    assert [bool(c) for c in task.conditions(view(lifted, placed), {}, layout)] == [
        True, True, True, False,
    ]  # fmt: skip
    assert [bool(c) for c in task.conditions(view(placed, placed), {}, layout)] == [
        False, True, False, True,
    ]  # fmt: skip
