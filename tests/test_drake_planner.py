"""The "drake" planner: every sample of every planned trajectory within the joint limits,
the scaled axis speeds, the accelerations, the workspace, and clear of the scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mlmd_plugins.drake.planner import DESCENT_TOLERANCE_M, DrakePlanner
from mlmd_plugins.drake.robot import joint_limits, speed_limits
from mlmd_plugins.drake.scenes import (
    default_cell,
    into_containers,
    make_object,
    random_scene,
    scene_of,
    tool_pose,
)
from pydrake.planning import RobotCollisionType

from mlmd.components import ComponentContext, MotionPlanner, StageError
from mlmd.config import ConfigError
from mlmd.model import ActionSequence, GripperCommand, Move, PickPlace
from mlmd.safety import check_plan as check_plan_safe

PHASES = ["approach", "grasp", "lift", "transfer", "place", "retreat"]


@pytest.fixture(scope="module")
def cell():
    return default_cell()


@pytest.fixture(scope="module")
def planner(cell):
    p = DrakePlanner(ComponentContext(cell, {}, Path("/tmp/unused"), "drake"))
    p.configure()
    return p


def true_gap(planner, q) -> float:
    """The smallest robot gap at q, measured independently of the planner's own number."""
    c = planner.checker.CalcRobotClearance(q, 0.05)
    if not len(c.distances()):
        return 0.05
    pad = [
        planner.options.padding_m if t == RobotCollisionType.kEnvironmentCollision else 0.0
        for t in c.collision_types()
    ]
    return float(np.min(c.distances() + np.array(pad)))


def check_plan(planner, cell, plan, steps: int) -> None:
    lower, upper = joint_limits(cell.robot)
    vmax = speed_limits(cell.robot)
    amax = vmax * planner.options.accel_factor
    phases = [i.phase if isinstance(i, Move) else ("close" if i.closed else "open") for i in plan.items]
    one = [*PHASES[:2], "close", *PHASES[2:5], "open", "retreat"]
    assert phases == one * steps
    previous_end = np.radians(cell.robot.home_deg)
    for move in plan.moves():
        t, q = move.trajectory.times, move.trajectory.positions
        assert np.all(np.diff(t) > 0)
        np.testing.assert_allclose(q[0], previous_end, atol=1e-9)  # moves join up
        previous_end = q[-1]
        assert np.all(q >= lower - 1e-9) and np.all(q <= upper + 1e-9)
        if len(t) > 2:
            v = np.diff(q, axis=0) / np.diff(t)[:, None]
            assert np.all(np.abs(v) <= vmax * 1.001), (
                f"{move.phase}: speed {np.max(np.abs(v) / vmax):.3f} x limit"
            )
            a = np.diff(v, axis=0) / np.diff(t)[1:, None]
            assert np.all(np.abs(a) <= amax * 1.05), (
                f"{move.phase}: accel {np.max(np.abs(a) / amax):.3f} x limit"
            )
        assert move.tcp_positions.shape == (len(t), 3)
        for point in move.tcp_positions:
            assert cell.workspace.contains(point, 1e-3)
    assert plan.checks["collision_free"] and plan.checks["speed_limits"] and plan.checks["joint_limits"]
    assert plan.checks["min_clearance_m"] >= plan.checks["padding_m"] - 1e-9
    assert check_plan_safe(plan, cell) == []  # the core's safety gate agrees


def test_is_a_motion_planner(planner):
    assert isinstance(planner, MotionPlanner)


def test_random_scenes_every_sample_within_limits_and_clear(planner, cell):
    rng = np.random.default_rng(3)
    for _ in range(4):
        scene = random_scene(cell, rng, dragged=2, containers=2)
        actions = into_containers(scene)
        plan = planner.plan(actions, scene)
        check_plan(planner, cell, plan, len(actions.steps))
        # the TCP is where the step said at grasp and at release
        grasps = [m for m in plan.moves() if m.phase in ("grasp", "place")]
        targets = [p for s in actions.steps for p in (s.pick, s.place)]
        for move, target in zip(grasps, targets, strict=True):
            np.testing.assert_allclose(move.tcp_positions[-1], target.position, atol=1e-3)
        # going down and up the tool keeps its yaw (no wrist turn spins the held part)
        for move in plan.moves():
            if move.phase in ("grasp", "lift", "place", "retreat"):
                yaws = [tcp_yaw(planner, q) for q in move.trajectory.positions]
                assert np.ptp(np.unwrap(yaws)) < 0.05, (move.phase, yaws)


def tcp_yaw(planner, q) -> float:
    R = planner.tcp_pose(np.asarray(q)).rotation().matrix()
    return float(np.arctan2(R[1, 0], R[0, 0]))


def test_ik_takes_the_wrist_turn_nearest_the_seed():
    from mlmd_plugins.drake.ik import nearest_turn

    lower = np.radians([-165, -110, -110, -160, -120, -400.0])
    upper = -lower
    seed = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 3.0])
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 3.0 - 2 * np.pi])  # the same pose, a turn away
    np.testing.assert_allclose(nearest_turn(q, seed, lower, upper), seed)
    wrist = np.array([0, 0, 0, 0, 0, 6.9])
    two_turns = nearest_turn(np.array([0, 0, 0, 0, 0, -6.5]), wrist, lower, upper)
    assert two_turns[5] == pytest.approx(-6.5 + 4 * np.pi)
    # a turn that would leave the limits is not taken: 1 + 2 pi is beyond 400 degrees
    assert nearest_turn(np.array([0, 0, 0, 0, 0, 1.0]), wrist, lower, upper)[5] == 1.0


def _hexagon_into_a_container(planner, cell):
    """A one-step scene (a hexagon and a white container) and its plan."""
    scene = scene_of(
        cell,
        [
            make_object(cell, "white_container", 0.45, 0.12, 0.3),
            make_object(cell, "hexagon", 0.38, -0.12, 0.5),
        ],
    )
    return scene, planner.plan(into_containers(scene), scene)


def test_clearance_is_independently_verified_with_the_world_of_each_phase(planner, cell):
    # replay: rebuild the world of a one-step plan and measure every sample of the
    # free-space moves (approach with every object present)
    scene, plan = _hexagon_into_a_container(planner, cell)
    approach = plan.moves()[0]
    from mlmd_plugins.drake.planner import _Job

    _Job(planner, scene)  # the start-of-job world: all objects where detected
    gaps = [true_gap(planner, q) for q in approach.trajectory.positions]
    assert min(gaps) >= planner.options.padding_m - 1e-9
    assert plan.checks["min_clearance_m"] <= min(gaps) + 1e-9


def test_a_clearance_below_its_bound_is_exact_and_one_above_it_says_so(planner, cell):
    # the planner asks Drake only for pairs nearer than the plan's smallest gap so far
    scene, plan = _hexagon_into_a_container(planner, cell)
    from mlmd_plugins.drake.planner import _Job

    job = _Job(planner, scene)
    for q in plan.moves()[0].trajectory.positions[::5]:
        full = job._clearance(q)
        for bound in (0.5 * full, full, 1.5 * full):
            bounded = job._clearance(q, bound)
            assert bounded == pytest.approx(full, abs=1e-12) if full < bound else bounded >= bound


def test_gripper_commands_follow_the_descent(planner, cell):
    scene = scene_of(
        cell,
        [
            make_object(cell, "black_container", 0.40, 0.15, 0.0),
            make_object(cell, "square", 0.40, -0.15, 0.0),
        ],
    )
    plan = planner.plan(into_containers(scene), scene)
    kinds = [type(i) for i in plan.items]
    assert kinds.count(GripperCommand) == 2
    close = plan.items[2]
    assert isinstance(close, GripperCommand) and close.closed and close.step_index == 0


def test_an_unreachable_step_names_the_step_and_the_reason(planner, cell):
    scene = scene_of(
        cell,
        [make_object(cell, "black_container", 0.40, 0.15, 0.0), make_object(cell, "round", 0.40, -0.15, 0.0)],
    )
    good = into_containers(scene).steps[0]
    far = PickPlace(1, "round", good.pick, tool_pose(np.array([0.95, 0.0, 0.03])), "black_container")
    with pytest.raises(StageError, match=r"step 1 \(transfer, round\).*out of reach"):
        planner.plan(ActionSequence(1, (good, far), "test"), scene)


def test_a_step_into_an_obstacle_fails(planner, cell):
    # placing the round part exactly where the square stands: the descent would crush it
    scene = scene_of(
        cell, [make_object(cell, "square", 0.42, 0.10, 0.0), make_object(cell, "round", 0.40, -0.15, 0.0)]
    )
    step = PickPlace(
        1,
        "round",
        tool_pose(np.array(scene.objects[1].position)),
        tool_pose(np.array([0.42, 0.10, 0.03])),
        "square",
    )
    with pytest.raises(StageError, match=r"step 0 \(place, round\)"):
        planner.plan(ActionSequence(1, (step,), "test"), scene)


def test_a_wrong_object_index_fails_clearly(planner, cell):
    scene = scene_of(cell, [make_object(cell, "round", 0.40, -0.15, 0.0)])
    step = PickPlace(
        3, "round", tool_pose(np.array([0.4, -0.15, 0.025])), tool_pose(np.array([0.4, 0.1, 0.03])), "x"
    )
    with pytest.raises(StageError, match="object_index 3"):
        planner.plan(ActionSequence(1, (step,), "test"), scene)


def test_bad_settings_name_the_key(cell):
    with pytest.raises(ConfigError, match=r"stages\.planner\.settings\.padding_m"):
        DrakePlanner(ComponentContext(cell, {"padding_m": "wide"}, Path("/tmp"), "drake"))
    with pytest.raises(ConfigError, match=r"settings\.nonsense"):
        DrakePlanner(ComponentContext(cell, {"nonsense": 1}, Path("/tmp"), "drake"))


def test_descents_are_vertical_lines_within_tolerance(planner, cell):
    scene = scene_of(
        cell,
        [make_object(cell, "white_container", 0.30, 0.22, 0.0), make_object(cell, "flower", 0.50, -0.2, 0.0)],
    )
    actions = into_containers(scene)
    plan = planner.plan(actions, scene)
    step = actions.steps[0]
    for move in plan.moves():
        if move.phase in ("grasp", "lift"):
            target = np.array(step.pick.position)
        elif move.phase in ("place", "retreat"):
            target = np.array(step.place.position)
        else:
            continue
        stray = np.linalg.norm(move.tcp_positions[:, :2] - target[:2], axis=1)
        assert np.max(stray) < DESCENT_TOLERANCE_M + 5e-4, f"{move.phase} strays {np.max(stray) * 1e3:.1f} mm"
        assert np.max(stray[[0, -1]]) < 1e-3  # exact at the ends


def test_a_part_lying_against_a_container_wall_is_lifted_out(planner, cell):
    # the demonstrator left it touching the wall; detection puts it 1 mm into it
    import dataclasses

    from mlmd.shapes import shape_of

    box = make_object(cell, "white_container", 0.42, 0.10, 0.0)
    inner = float(shape_of("white_container").inner_outline()[:, 0].max())
    r = float(shape_of("flower").outline[:, 0].max())  # a petal towards the wall, the tool clear of it
    x = 0.42 + inner - r + 0.001
    h = shape_of("flower").height + shape_of("white_container").floor  # eq. (2) counts the floor
    part = dataclasses.replace(
        make_object(cell, "flower", x, 0.10, 0.0), position=(x, 0.10, cell.table.height + h), height=h
    )
    scene = scene_of(cell, [box, part])
    out = tool_pose(np.array([0.40, -0.15, cell.table.height + shape_of("flower").height]))
    step = PickPlace(1, "flower", tool_pose(np.array(part.position)), out, "table")
    plan = planner.plan(ActionSequence(1, (step,), "test"), scene)
    check_plan(planner, cell, plan, 1)
    # the held part is checked against the scene again once it is out
    payload, world = planner.payload, planner.plant.world_body()
    assert not planner.checker.IsCollisionFilteredBetween(payload, world)


def test_a_part_against_a_wall_the_tool_would_hit_is_taken_off_centre(planner, cell, monkeypatch):
    # a square touching a black container's wall (1 mm into it, as detected): the wall
    # stands 2 mm above the square's top, and the shaft over its centre would hit it
    import dataclasses

    import mlmd_plugins.drake.planner as planner_module

    from mlmd.goals import inside_by
    from mlmd.shapes import shape_of

    box = make_object(cell, "black_container", 0.42, 0.10, 0.0)
    inner = float(shape_of("black_container").inner_outline()[:, 0].max())
    half = float(shape_of("square").outline[:, 0].max())
    x = 0.42 + inner - half + 0.001
    h = shape_of("square").height + shape_of("black_container").floor
    part = dataclasses.replace(
        make_object(cell, "square", x, 0.10, 0.0), position=(x, 0.10, cell.table.height + h), height=h
    )
    scene = scene_of(cell, [box, part])
    target = np.array([0.40, -0.15, cell.table.height + shape_of("square").height])
    step = PickPlace(1, "square", tool_pose(np.array(part.position)), tool_pose(target), "table")
    with monkeypatch.context() as m:
        m.setattr(planner_module, "CUP_OFFSETS_M", ())
        with pytest.raises(StageError, match=r"step 0 \(grasp, square\): every IK solution .* collides"):
            planner.plan(ActionSequence(1, (step,), "test"), scene)
    plan = planner.plan(ActionSequence(1, (step,), "test"), scene)
    check_plan(planner, cell, plan, 1)
    moves = [i for i in plan.items if isinstance(i, Move)]
    at_pick = planner.tcp_pose(np.asarray(moves[1].trajectory.positions[-1])).translation()
    at_place = planner.tcp_pose(np.asarray(moves[4].trajectory.positions[-1])).translation()
    cup = at_pick - np.array(part.position)
    # off the centre, away from the wall, still on the square's top face
    assert 0.003 < np.linalg.norm(cup[:2]) < 0.009 and cup[0] < 0
    assert inside_by(at_pick[:2], shape_of("square").placed(x, 0.10, 0.0), 0.008)
    # set down with the same offset: the square's centre lands on the target
    assert np.allclose(at_place - target, cup, atol=1e-3)


def test_ik_restarts_from_home_when_the_seed_leads_nowhere(planner):
    from mlmd_plugins.drake.ik import TcpIk

    target = np.array([0.40, 0.05, 0.10])
    args = (planner.plant, planner.handles, planner.lower, planner.upper, 0, np.random.default_rng(0))
    bare, homed = TcpIk(*args, closed_form=False), TcpIk(*args, home=planner.q_home, closed_form=False)
    # a seed SNOPT does not get from to a tool-down pose at the target
    rng = np.random.default_rng(5)
    seed = next(s for s in (rng.uniform(planner.lower, planner.upper) for _ in range(50))
                if bare.solve(target, None, s) is None)  # fmt: skip
    q = homed.solve(target, None, seed)
    assert q is not None
    np.testing.assert_allclose(planner.tcp_pose(q).translation(), target, atol=2e-4)


def test_ik_solves_a_near_target_with_its_yaw_by_newton_steps_and_the_rest_by_snopt(planner):
    from mlmd_plugins.drake.ik import TcpIk, tool_down

    args = (planner.plant, planner.handles, planner.lower, planner.upper, 0, np.random.default_rng(0))
    newton = TcpIk(*args, newton_reach_m=0.1, closed_form=False)
    snopt = TcpIk(*args, newton_reach_m=0.0, closed_form=False)
    seed = snopt.solve(np.array([0.40, 0.05, 0.18]), 0.3, planner.q_home)
    assert seed is not None
    below = np.array([0.40, 0.05, 0.10])  # 8 cm straight down: a descent's end
    q = newton.solve(below, 0.3, seed)
    assert (newton.newton_solves, newton.solves) == (1, 0)  # no program solved
    X = planner.tcp_pose(q)
    np.testing.assert_allclose(X.translation(), below, atol=1e-7)  # the exact pose
    np.testing.assert_allclose(X.rotation().matrix(), tool_down(0.3).matrix(), atol=1e-7)
    # SNOPT's answer lies within its tolerances of the same pose, near the same joints
    q_snopt = snopt.solve(below, 0.3, seed)
    assert np.max(np.abs(q - q_snopt)) < 0.01
    np.testing.assert_allclose(planner.tcp_pose(q_snopt).translation(), below, atol=2e-4)
    # beyond the reach, with its yaw free, or refused: SNOPT solves it as before
    far = np.array([0.30, -0.20, 0.12])
    assert newton.solve(far, 0.3, seed) is not None
    assert newton.solve(below, None, seed) is not None
    assert newton.solve(below, 0.3, seed, accept=lambda q: q[0] > 5.0) is None
    assert newton.newton_solves == 2 and newton.solves >= 3


def test_the_closed_form_gives_every_solution_of_a_pose_exactly(planner):
    from mlmd_plugins.drake.closed_ik import ClosedFormIk

    closed = ClosedFormIk.of(planner.plant, planner.handles.tcp)
    assert closed is not None
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(planner.lower, planner.upper)
        X = planner.tcp_pose(q)
        found = list(closed.solutions(X.translation(), X.rotation().matrix(), q))
        assert 1 <= len(found) <= 8
        wrapped = [np.arctan2(np.sin(s - q), np.cos(s - q)) for s in found]
        assert min(np.max(np.abs(w)) for w in wrapped) < 1e-9  # the configuration itself is one
        for s in found:  # and each of them is the same pose, in Drake's kinematics
            assert closed.reaches(planner.tcp_pose(s), X.translation(), X.rotation().matrix())


def test_ik_takes_the_nearest_accepted_closed_form_solution_and_snopt_only_where_none_is(planner):
    from mlmd_plugins.drake.ik import SEED_WEIGHTS, TcpIk, tool_down

    args = (planner.plant, planner.handles, planner.lower, planner.upper, 0, np.random.default_rng(0))
    closed, snopt = TcpIk(*args, home=planner.q_home), TcpIk(*args, home=planner.q_home, closed_form=False)
    seed = planner.q_home
    for target, yaw in [((0.40, 0.05, 0.10), 0.3), ((0.30, -0.20, 0.12), None), ((0.35, 0.22, 0.2), -1.0)]:
        q = closed.solve(np.array(target), yaw, seed)
        X = planner.tcp_pose(q)
        np.testing.assert_allclose(X.translation(), target, atol=1e-7)  # exact, where SNOPT stops near
        np.testing.assert_allclose(X.rotation().matrix()[:, 2], [0.0, 0.0, -1.0], atol=1e-7)
        if yaw is None:
            assert q[5] == pytest.approx(seed[5])  # the tool's turn that moves the arm least
        else:
            np.testing.assert_allclose(X.rotation().matrix(), tool_down(yaw).matrix(), atol=1e-7)
        # the solution SNOPT reaches from the seed, within its tolerances
        assert np.max(np.abs(q - snopt.solve(np.array(target), yaw, seed))) < 0.02
    assert (closed.closed_form_solves, closed.solves, closed.newton_solves) == (3, 0, 0)
    # offered nearest first; every closed-form solution refused, the numeric solver is tried
    rng = np.random.default_rng(1)
    exact: list[np.ndarray] = []
    for _ in range(100):
        target = planner.tcp_pose(rng.uniform(planner.lower, planner.upper)).translation()
        offered: list[np.ndarray] = []
        refuse = lambda q, o=offered: o.append(q) and False  # noqa: E731
        nearest = closed.solve(target, None, seed)
        if nearest is None or closed.solve(target, None, seed, accept=refuse) is not None:
            continue
        exact = [q for q in offered if np.linalg.norm(planner.tcp_pose(q).translation() - target) < 1e-9]
        if len(exact) >= 2:
            break
    cost = [float(np.sum(SEED_WEIGHTS * (q - seed) ** 2)) for q in exact]
    assert len(exact) >= 2 and np.allclose(exact[0], nearest) and cost == sorted(cost)
    assert closed.solves >= 1 and len(offered) > len(exact)


def test_an_arm_whose_tcp_is_off_the_last_axis_has_no_closed_form(cell):
    import dataclasses

    from mlmd_plugins.drake.cell import build_robot_diagram
    from mlmd_plugins.drake.closed_ik import ClosedFormIk

    tool = dataclasses.replace(cell.robot.tool, tcp_offset=(0.02, 0.0, 0.10))
    offset = dataclasses.replace(cell, robot=dataclasses.replace(cell.robot, tool=tool))
    diagram, handles = build_robot_diagram(offset)
    assert ClosedFormIk.of(diagram.plant(), handles.tcp) is None  # solved numerically, as before
    diagram, handles = build_robot_diagram(cell)
    assert ClosedFormIk.of(diagram.plant(), handles.tcp) is not None


@pytest.mark.parametrize("name", ["round", "flower", "square", "letter_g"])
def test_a_part_is_checked_as_a_polygon_of_few_vertices_around_its_hull(name):
    import cv2
    from mlmd_plugins.drake.cell import COLLISION_HULL_VERTICES, covering_outline

    from mlmd.shapes import shape_of

    outline = shape_of(name).outline
    hull = cv2.convexHull(outline.astype(np.float32)).reshape(-1, 2).astype(float)
    cover = covering_outline(outline)
    assert len(cover) <= COLLISION_HULL_VERTICES
    if len(hull) <= COLLISION_HULL_VERTICES:  # few vertices already: the hull itself
        np.testing.assert_allclose(cover, hull)
    # every point of the outline lies inside the cover (conservative) ...
    inside = [cv2.pointPolygonTest(cover.astype(np.float32), (float(x), float(y)), True) for x, y in outline]
    assert min(inside) >= -1e-6
    # ... and the cover hugs the hull: no corner of it a millimetre outside
    gap = [-cv2.pointPolygonTest(hull.astype(np.float32), (float(x), float(y)), True) for x, y in cover]
    assert max(gap) < 0.001
