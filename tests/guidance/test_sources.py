"""Guidance sources and frames with messages as they arrive (CDR bytes decoded), the control loop using the
sub-goal and map-frame goals, and the whole path over Zenoh: TF, Path and OccupancyGrid in, hdlrm/plan out."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from helpers.loop_rig import make_rig, odom_msg, scan_msg

from hdlrm.runtime.config import GuidanceConfig, RuntimeConfig
from hdlrm.runtime.control.safety import StopReason
from hdlrm.runtime.guidance.frames import FrameError, FrameTree
from hdlrm.runtime.guidance.guidance import Guidance, path_message
from hdlrm.runtime.guidance.planner import FieldPlanner
from hdlrm.runtime.guidance.service import GuidanceService
from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.transport.zenoh_transport import ZenohTransport

# map -> odom: odom's origin sits at (2, 1) in map, rotated +90 degrees
TF_X, TF_Y, TF_YAW = 2.0, 1.0, math.pi / 2


def cdr(msg: m.Message) -> m.Message:
    """What a subscriber gets: the message through its CDR bytes."""
    return type(msg).decode(msg.encode())


def tf_msg(parent: str = "map", child: str = "odom", x: float = TF_X, y: float = TF_Y, yaw: float = TF_YAW
           ) -> m.TFMessage:
    tr = m.Transform(m.Vector3(x, y, 0.0), m.yaw_to_quaternion(yaw))
    return m.TFMessage([m.TransformStamped(m.Header(m.Time(1, 0), "odom"), "base_link"),  # not ours: ignored
                        m.TransformStamped(m.Header(m.Time(1, 0), parent), child, tr)])


def map_to_odom_point(x: float, y: float) -> tuple[float, float]:
    """Hand-computed inverse of the TF above: p_odom = R(-yaw) (p_map - t)."""
    dx, dy = x - TF_X, y - TF_Y
    c, s = math.cos(-TF_YAW), math.sin(-TF_YAW)
    return (c * dx - s * dy, s * dx + c * dy)


def goal_in(frame: str, x: float, y: float) -> m.PoseStamped:
    return m.PoseStamped(m.Header(m.Time(0, 0), frame), m.Pose(m.Point(x, y, 0.0)))


def grid_with_wall(frame: str = "map") -> m.OccupancyGrid:
    """10 x 10 m at 0.1 m with origin (-3, -4) in ``frame``: a wall along map x = 4 with a door at y in [4, 5]."""
    occ = np.zeros((100, 100), np.int8)
    occ[:, 70] = 100
    occ[80:90, 70] = 0
    info = m.MapMetaData(m.Time(0, 0), 0.1, 100, 100, m.Pose(m.Point(-3.0, -4.0, 0.0)))
    return m.OccupancyGrid(m.Header(m.Time(0, 0), frame), info, occ.ravel())


# --- frames ------------------------------------------------------------------------------------------------

def test_map_to_odom_from_tf_either_direction_and_expiry() -> None:
    ft = FrameTree("odom", "map", timeout_s=2.0)
    with pytest.raises(FrameError, match="no map -> odom"):
        ft.map_to_odom(0.0)
    assert ft.on_tf(cdr(tf_msg()), t=10.0) == 1
    gx, gy = ft.to_odom("map", 2.0, 3.0, now=10.5)
    assert (gx, gy) == pytest.approx(map_to_odom_point(2.0, 3.0)) and (gx, gy) == pytest.approx((2.0, 0.0))
    with pytest.raises(FrameError, match="old"):
        ft.to_odom("map", 2.0, 3.0, now=13.0)
    # odom -> map published instead (the inverse edge) gives the same point
    inv = FrameTree("odom", "map")
    inv_tf = m.TFMessage([m.TransformStamped(m.Header(m.Time(1, 0), "odom"), "map",
                                             m.Transform(m.Vector3(-1.0, 2.0, 0.0), m.yaw_to_quaternion(-TF_YAW)))])
    inv.on_tf(cdr(inv_tf), t=0.0)
    assert inv.to_odom("map", 2.0, 3.0, now=0.0) == pytest.approx((2.0, 0.0))
    # tf_static never expires; odom frames pass through; others are refused
    st = FrameTree("odom", "map", timeout_s=0.1)
    st.on_tf(cdr(tf_msg()), t=0.0, static=True)
    assert st.to_odom("/map", 2.0, 3.0, now=1e6) == pytest.approx((2.0, 0.0))
    assert st.to_odom("", 1.0, 2.0, now=0.0) == (1.0, 2.0) and st.to_odom("odom", 1.0, 2.0, now=0.0) == (1.0, 2.0)
    with pytest.raises(FrameError, match="base_link"):
        st.to_odom("base_link", 0.0, 0.0, now=0.0)


def test_bad_transform_is_counted_not_used() -> None:
    ft = FrameTree()
    bad = tf_msg()
    bad.transforms[1].transform.rotation = m.Quaternion(0.0, 0.0, 0.0, 0.0)
    assert ft.on_tf(cdr(bad), t=0.0) == 0 and ft.rejected == 1 and not ft.available(0.0)


# --- sources -------------------------------------------------------------------------------------------------

def engine(**kw: Any) -> tuple[Guidance, FrameTree]:
    ft = FrameTree("odom", "map")
    return Guidance(GuidanceConfig(**{"online": False, **kw}), ft, clock=lambda: 0.0), ft


def test_plan_in_map_frame_gives_the_subgoal_in_odom() -> None:
    g, ft = engine(lookahead_m=1.5)
    g.on_tf(cdr(tf_msg()), t=0.0)
    # the robot at odom (0, 0) = map (2, 1); the plan runs along map +x to map (6, 1)
    path = path_message("map", np.array([[2.0, 1.0], [4.0, 1.0], [6.0, 1.0]]), 0.0)
    assert g.on_plan(cdr(path), t=0.0)
    seq = g.set_goal("map", 6.0, 1.0)
    g.set_pose(0.0, 0.0, 0.0)
    sg = g.step(now=0.1)
    assert sg is not None and sg.source == "plan" and sg.goal_seq == seq
    assert (sg.x, sg.y) == pytest.approx(map_to_odom_point(3.5, 1.0)) and (sg.x, sg.y) == pytest.approx((0.0, -1.5))
    assert g.subgoal_for(seq, now=0.5) is sg and g.subgoal_for(seq, now=5.0) is None  # ages out
    assert g.subgoal_for(seq + 1, now=0.2) is None  # never used for another goal


def test_source_priority_and_fallbacks() -> None:
    g, ft = engine(lookahead_m=1.0, plan_timeout_s=2.0)
    g.set_goal("map", 6.0, 4.5)
    g.set_pose(0.0, 0.0, 0.0)
    assert g.step(now=0.0) is None and g.source == "none" and "no plan, map or online map" in g.reason
    assert g.on_map(cdr(grid_with_wall()), t=0.0)
    assert g.step(now=0.1) is None and "map: no map -> odom" in g.reason  # a map-frame map needs map -> odom
    g.on_tf(cdr(tf_msg()), t=0.1)
    sg = g.step(now=0.2)
    assert sg is not None and sg.source == "map"
    # a plan that ends elsewhere is not ours: the map stays in use, the reason is counted in status
    g.on_plan(cdr(path_message("map", np.array([[2.0, 1.0], [2.0, -3.0]]), 0.0)), t=0.2)
    assert g.step(now=0.3).source == "map"  # type: ignore[union-attr]
    g.on_plan(cdr(path_message("map", np.array([[2.0, 1.0], [6.0, 4.5]]), 0.0)), t=0.3)
    assert g.step(now=0.4).source == "plan"  # type: ignore[union-attr]
    assert g.step(now=3.0).source == "map"  # type: ignore[union-attr]  # the plan went stale
    g.on_plan(cdr(m.Path(m.Header(frame_id="map"))), t=3.0)  # an empty plan: the planner gave up
    assert g.step(now=3.1).source == "map"  # type: ignore[union-attr]
    st = g.status()
    assert st["source"] == "map" and st["map_to_odom"] is True and st["replans"] >= 1


def test_map_subgoal_leads_to_the_door() -> None:
    g, ft = engine(lookahead_m=1.5, plan_resolution_m=0.1)
    ft.on_tf(cdr(tf_msg("map", "odom", 0.0, 0.0, 0.0)), t=0.0, static=True)  # map = odom
    g.on_map(cdr(grid_with_wall("map")), t=0.0)
    g.set_goal("map", 5.5, 0.0)  # straight ahead, behind the wall at x = 4; the door is at y in [4, 5]
    g.set_pose(1.0, 0.0, 0.0)
    sg = g.step(now=0.0)
    assert sg is not None and sg.source == "map"
    assert sg.y > 0.5 and math.hypot(sg.x - 1.0, sg.y) <= 1.5 + 1e-6  # heads up toward the door
    assert g.path is not None and g.path[0] == "map"
    door_rows = g.path[1][np.abs(g.path[1][:, 0] - 4.05) < 0.1]
    assert len(door_rows) and (door_rows[:, 1] > 4.0).all() and (door_rows[:, 1] < 5.0).all()


def test_inputs_in_other_frames_are_rejected_and_counted() -> None:
    g, _ = engine()
    assert not g.on_plan(cdr(path_message("base_link", np.zeros((2, 2)), 0.0)), t=0.0)
    rotated = grid_with_wall()
    rotated.info.origin.orientation = m.yaw_to_quaternion(0.3)
    assert not g.on_map(cdr(rotated), t=0.0)
    assert not g.on_map(cdr(grid_with_wall("laser")), t=0.0)
    assert g.rejected == {"plan": 1, "map": 2} and "laser" in (g.last_rejection or "")


def test_online_source_from_scans() -> None:
    g, _ = engine(online=True, lookahead_m=1.5)
    g.set_goal("odom", 4.0, 0.0)
    # a wall 2 m ahead, |y| <= 1.5 m: the sub-goal swings out to pass it
    n = 360
    ang = -math.pi + 2 * math.pi / n * np.arange(n)
    r = np.full(n, np.inf, np.float32)
    front = np.cos(ang) > 0.8
    r[front] = 2.0 / np.cos(ang[front])
    scan = m.LaserScan(m.Header(m.Time(0, 0), "laser"), -math.pi, math.pi, 2 * math.pi / n, 0.0, 0.0, 0.1, 10.0, r)
    for k in range(3):
        g.observe(0.0, 0.0, 0.0, cdr(scan))  # type: ignore[arg-type]
        sg = g.step(now=0.1 * k)
    assert sg is not None and sg.source == "online" and abs(sg.y) > 0.3
    assert g.status()["online_map_updates"] == 3


# --- the control loop ------------------------------------------------------------------------------------------

class Spy:
    """Wraps a policy and keeps the goal the policy saw, read back from the state input (robot at the odom
    origin facing +x: the goal is distance x (cos, sin) of the bearing)."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.seen: list[dict[str, Any]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _keep(self, state: np.ndarray) -> None:
        st = np.asarray(state, np.float64).reshape(-1, 5)[0]
        d = st[0] * self.inner.meta.state.goal_distance_max
        self.seen.append({"state": st.copy(), "goal": (d * st[2], d * st[1])})

    def q_values(self, scan: Any, state: Any, image: Any = None) -> Any:
        self._keep(state)
        return self.inner.q_values(scan, state, image)

    def act(self, obs: dict[str, Any]) -> Any:
        self._keep(obs["state"])
        return self.inner.act(obs)


def spy_rig(tmp_path: Any) -> tuple[Any, Spy]:
    from helpers.onnx_policy import action_index, default_metadata, write_policy

    from hdlrm.runtime.policies.onnx_q import OnnxPolicy

    meta = default_metadata()
    spy = Spy(OnnxPolicy(write_policy(tmp_path / "p.onnx", meta, "fixed", prefer=action_index(meta, 0.4, 0.0))))
    return make_rig(tmp_path, policy=spy), spy


def test_loop_takes_map_goals_through_tf_and_drives_to_the_subgoal(tmp_path: Any) -> None:
    rig, spy = spy_rig(tmp_path)
    loop = rig.loop
    try:
        g = Guidance(GuidanceConfig(online=False, lookahead_m=1.5), loop.frames, clock=rig.clock)
        loop.guidance = g
        assert loop.on_goal(goal_in("map", 2.0, 3.0).encode())
        assert not loop.on_goal(goal_in("base_link", 1.0, 0.0).encode())  # neither odom nor map: counted
        assert loop.rejected["goal"] == 1 and "base_link" in (loop.last_rejection or "")
        n_warm = len(spy.seen)  # the loop's warm-up call
        res = rig.step()
        assert StopReason.NO_TRANSFORM in res.reasons and len(spy.seen) == n_warm  # no map -> odom: stopped
        loop.frames.on_tf(cdr(tf_msg()), t=rig.clock())
        res = rig.step()
        assert res.reasons == [] and spy.seen[-1]["goal"] == pytest.approx((2.0, 0.0), abs=1e-5)  # the goal, in odom
        assert loop.policy_target == "goal"
        # a plan in map arrives; the guidance thread's step makes the sub-goal the policy's target
        g.on_plan(cdr(path_message("map", np.array([[2.0, 1.0], [2.0, 3.0]]), 0.0)), t=rig.clock())
        g.step()
        rig.step()
        assert loop.policy_target == "plan"
        assert spy.seen[-1]["goal"] == pytest.approx(map_to_odom_point(2.0, 2.5), abs=1e-5)  # 1.5 m along the plan
        state = spy.seen[-1]["state"]
        assert state[0] == pytest.approx(1.5 / 10.0, rel=1e-5)  # distance to the sub-goal, not to the goal
        # reaching the goal is judged on the goal itself (in odom), not on the sub-goal
        res = rig.step(odom=odom_msg(1.9, 0.0))
        assert StopReason.GOAL_REACHED in res.reasons
    finally:
        rig.close()


# --- over Zenoh ----------------------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.mark.parametrize("key_style", ["bridge", "rmw_zenoh"])
def test_guidance_service_over_zenoh(tmp_path: Any, key_style: str) -> None:
    rig, spy = spy_rig(tmp_path)
    cfg = RuntimeConfig()
    cfg.guidance.online = True
    svc = GuidanceService(cfg, rig.loop)
    ep = f"tcp/127.0.0.1:{free_port()}"
    robot = ZenohTransport(listen=[ep], key_style=key_style)  # type: ignore[arg-type]
    ros = ZenohTransport(connect=[ep], key_style=key_style)  # type: ignore[arg-type]
    got: list[m.Path] = []
    maps: list[m.OccupancyGrid] = []
    try:
        robot.open()
        ros.open()
        svc.open(robot)
        ros.subscribe_latest("hdlrm/plan", m.Path, lambda r: got.append(r.msg))
        ros.subscribe_latest("hdlrm/map", m.OccupancyGrid, lambda r: maps.append(r.msg))
        tf_pub = ros.publisher("tf_static", m.TFMessage)
        map_pub = ros.publisher("map", m.OccupancyGrid)
        time.sleep(0.3)  # let the subscriptions reach the peer
        tf_pub.put(tf_msg("map", "odom", 0.0, 0.0, 0.0))
        map_pub.put(grid_with_wall("map"))
        assert wait_for(lambda: svc.guidance._map_msg is not None and rig.loop.frames.available(rig.clock()))
        assert rig.loop.on_goal(goal_in("map", 5.5, 0.0))
        rig.step(odom=odom_msg(1.0, 0.0))  # hands the scan and pose to guidance
        svc.tick(rig.clock())
        rig.step(odom=odom_msg(1.0, 0.0))
        assert rig.loop.policy_target == "map" and spy.seen[-1]["goal"][1] > 0.5  # toward the door


        def tick_until_received() -> bool:  # a put before the peer's route is known is lost: keep ticking
            rig.clock.t += 1.1  # > replan_period_s and map_publish_period_s: a new path and a new map
            rig.loop.on_odom(odom_msg(1.0, 0.0))
            rig.loop.on_scan(scan_msg())
            svc.tick(rig.clock())
            time.sleep(0.05)
            return len(got) > 0 and len(maps) > 0

        assert wait_for(tick_until_received, timeout=10.0)
        assert got[-1].header.frame_id == "map" and len(got[-1].poses) > 10
        assert maps[-1].header.frame_id == "odom" and maps[-1].info.width == 400
        assert svc.status()["source"] == "map"
        # a Nav2-style plan to the same goal arrives on `plan`: it takes over from our own planner
        plan_pub = ros.publisher("plan", m.Path)

        def plan_in_use() -> bool:
            plan_pub.put(path_message("map", np.array([[1.0, 0.0], [1.0, -2.0], [5.5, -2.0], [5.5, 0.0]]), 0.0))
            time.sleep(0.05)
            svc.tick(rig.clock())
            return svc.guidance.source == "plan"

        assert wait_for(plan_in_use)
        for _ in range(30):  # the clock jumps above were a stall for the loop: cycles until it drives again
            rig.loop.tick()
            res = rig.step(odom=odom_msg(1.0, 0.0))
            svc.tick(rig.clock())
            if not res.reasons:
                break
        assert res.reasons == [] and rig.loop.policy_target == "plan"
        # the sub-goal (1, -1.5), 1.5 m along the plan, as the policy sees it from the robot at (1, 0)
        assert spy.seen[-1]["goal"] == pytest.approx((0.0, -1.5), abs=1e-4)
    finally:
        ros.close()
        robot.close()
        rig.close()


def test_static_map_costmap_is_built_once_per_map() -> None:
    g, ft = engine(lookahead_m=1.5, replan_period_s=0.5)
    ft.on_tf(cdr(tf_msg("map", "odom", 0.0, 0.0, 0.0)), t=0.0, static=True)
    g.on_map(cdr(grid_with_wall("map")), t=0.0)
    g.set_goal("map", 5.5, 0.0)
    g.set_pose(1.0, 0.0, 0.0)
    g.step(now=0.0)
    first = g._costmap
    g.step(now=1.0)  # periodic replan: a new distance field on the same costmap
    assert g.replans == 2 and g._costmap is first
    g.on_map(cdr(grid_with_wall("map")), t=1.0)  # a new map message: a new costmap
    g.step(now=1.1)
    assert g.replans == 3 and g._costmap is not first


def test_static_map_replans_reuse_the_field_while_the_goal_stays() -> None:
    g, ft = engine(lookahead_m=1.5, replan_period_s=0.5)
    ft.on_tf(cdr(tf_msg("map", "odom", 0.0, 0.0, 0.0)), t=0.0, static=True)
    g.on_map(cdr(grid_with_wall("map")), t=0.0)
    g.set_goal("map", 5.5, 0.0)
    g.set_pose(1.0, 0.0, 0.0)
    first = g.step(now=0.0)
    planner = g._planner
    assert first is not None and planner is not None and not planner.complete  # stopped past the robot
    g.set_pose(-2.5, -3.5, 0.0)  # the robot is pushed far back, off the computed region
    sg = g.step(now=1.0)  # periodic replan: the same field, grown to the robot
    assert g.replans == 2 and g._planner is planner and planner.reachable(-2.5, -3.5)
    assert sg is not None and sg.source == "map" and g.path is not None
    assert g.path[1][0] == pytest.approx((-2.5, -3.5)) and g.path[1][-1] == pytest.approx((5.5, 0.0))
    g.set_goal("map", -2.0, 3.0)  # a new goal: a new field
    g.step(now=1.1)
    assert g.replans == 3 and g._planner is not planner


def test_online_replans_reuse_the_field_while_the_obstacles_are_unchanged() -> None:
    g, _ = engine(online=True, lookahead_m=1.5, replan_period_s=0.5)
    g.set_goal("odom", 4.0, 0.0)
    n = 360
    ang = -math.pi + 2 * math.pi / n * np.arange(n)

    def wall_scan(dist: float) -> m.LaserScan:
        r = np.full(n, np.inf, np.float32)
        front = np.cos(ang) > 0.8
        r[front] = dist / np.cos(ang[front])
        return m.LaserScan(m.Header(m.Time(0, 0), "laser"), -math.pi, math.pi, 2 * math.pi / n, 0.0, 0.0, 0.1,
                           10.0, r)

    for k in range(3):  # the wall is seen (its cells cross the obstacle threshold on the first scan)
        g.observe(0.0, 0.0, 0.0, cdr(wall_scan(2.0)))  # type: ignore[arg-type]
        g.step(now=0.2 * k)
    first = g._planner
    assert first is not None and g.replans >= 1
    replans, first_costmap, first_field = g.replans, first.costmap, first.field
    g.observe(0.0, 0.0, 0.0, cdr(wall_scan(2.0)))  # type: ignore[arg-type]
    g.step(now=1.0)  # periodic replan, same obstacles: the same costmap and field
    assert g.replans == replans + 1 and g._planner is first
    assert first.costmap is first_costmap and first.field is first_field
    # returns from behind the wall (cells never seen before): new obstacles, a new costmap and field
    g.observe(0.0, 0.0, 0.0, cdr(wall_scan(3.0)))  # type: ignore[arg-type]
    sg = g.step(now=2.0)
    # the field was repaired onto the new costmap (the goal side of the wave kept), not reused as it was
    assert g.replans == replans + 2 and g._planner is first and first.costmap is not first_costmap
    assert sg is not None and sg.source == "online"
    fresh = FieldPlanner(first.costmap, (4.0, 0.0), start_xy=(0.0, 0.0))
    np.testing.assert_allclose(first.path_from(0.0, 0.0), fresh.path_from(0.0, 0.0))


def test_an_updated_map_for_the_same_goal_repairs_the_field() -> None:
    g, ft = engine(lookahead_m=1.5, replan_period_s=0.5)
    ft.on_tf(cdr(tf_msg("map", "odom", 0.0, 0.0, 0.0)), t=0.0, static=True)
    g.on_map(cdr(grid_with_wall("map")), t=0.0)
    g.set_goal("map", 5.5, 0.0)
    g.set_pose(1.0, 0.0, 0.0)
    g.step(now=0.0)
    planner, costmap = g._planner, g._costmap
    assert planner is not None and costmap is not None
    g.on_map(cdr(grid_with_wall("map")), t=0.1)  # re-published, identical: the same costmap, no new field
    g.step(now=0.2)
    assert g._planner is planner and g._costmap is not None and g._costmap[1] is costmap[1]
    assert planner.costmap is costmap[1]
    updated = grid_with_wall("map")
    occ = updated.grid().copy()
    occ[35:45, 20:22] = 100  # a new obstacle between the robot and the wall (an updated SLAM map)
    updated.data = occ.ravel()
    g.on_map(cdr(updated), t=0.3)
    sg = g.step(now=0.4)
    assert g._planner is planner and planner.costmap is not costmap[1]  # repaired onto the new costmap
    assert sg is not None and sg.source == "map"
    fresh = FieldPlanner(planner.costmap, (5.5, 0.0), start_xy=(1.0, 0.0))
    np.testing.assert_allclose(planner.path_from(1.0, 0.0), fresh.path_from(1.0, 0.0))
    g.set_goal("map", -2.0, 3.0)  # another goal: a new field
    g.step(now=0.5)
    assert g._planner is not planner
