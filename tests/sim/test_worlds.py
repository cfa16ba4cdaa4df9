"""Worlds: reproducible from (type, seed), reachable goals, valid configs, pedestrian model sanity."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hdlrm.sim_bridge.fast.pedestrians import PedestrianModel
from hdlrm.sim_bridge.worlds import (
    ENV_TYPES,
    geodesic_field,
    load_world_config,
    make_scenario,
    static_clearance,
)


@pytest.mark.parametrize("env_type", ENV_TYPES)
def test_reproducible_and_reachable(env_type):
    a, b = make_scenario(env_type, 42), make_scenario(env_type, 42)
    assert np.array_equal(a.walls, b.walls) and a.start == b.start and a.goal == b.goal
    assert np.array_equal(a.peds.positions, b.peds.positions)
    c = make_scenario(env_type, 43)
    # a different seed, a different scenario (the crowd crossings keep CrowdNav's fixed start; their crowd moves)
    assert c.start != a.start or not np.array_equal(c.peds.positions, a.peds.positions)
    for s in range(4):
        sc = make_scenario(env_type, s)
        r = sc.robot.radius
        clear = static_clearance(np.array([sc.start[0], sc.goal[0]]), np.array([sc.start[1], sc.goal[1]]),
                                 sc.walls, sc.cylinders, sc.boxes)
        assert np.all(clear > r)  # start and goal are free for the robot disc
        straight = np.hypot(sc.goal[0] - sc.start[0], sc.goal[1] - sc.start[1])
        assert straight - sc.goal_tolerance - 1e-6 <= sc.shortest_path_length < 4 * straight
        # the string-pulled path keeps the robot disc clear of static geometry: every shortcut it took was
        # checked at the robot radius; a step between neighbouring grid cells is kept unchecked (both centres
        # are free; the step can cut a convex corner, at most down to sqrt(r^2 - (h sqrt(2) / 2)^2))
        t = np.linspace(0, 1, 20)
        seg = sc.path[:-1, None, :] + (sc.path[1:] - sc.path[:-1])[:, None, :] * t[None, :, None]
        h = sc.grid_resolution
        step = np.hypot(*(sc.path[1:] - sc.path[:-1]).T)
        bound = np.where(step <= h * np.sqrt(2) + 1e-9, np.sqrt(r * r - 0.5 * h * h), r)
        clear = static_clearance(seg[..., 0].ravel(), seg[..., 1].ravel(), sc.walls, sc.cylinders, sc.boxes)
        assert np.all(clear.reshape(seg.shape[:2]).min(axis=1) > bound - 1e-3)
        assert np.count_nonzero(step > h * np.sqrt(2) + 1e-9) >= 1  # the path is string-pulled, not the grid
        assert sc.time_limit_s >= 15.0
        assert np.all(sc.peds.pref_speed >= 0.3) and np.all(sc.peds.pref_speed <= 1.5)


def test_geodesic_field_goes_round_walls():
    free = np.ones((5, 9), bool)
    free[0:4, 4] = False  # a wall with a gap at the bottom row
    f = geodesic_field(free, (0, 0), 1.0)
    assert f[0, 0] == 0 and not np.isfinite(f[0, 4])
    assert f[0, 8] > 8.0  # must detour through row 4
    assert f[0, 3] == pytest.approx(3.0)


def test_config_errors_are_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[world]\nenv_type = "semi"\nbogus = 1\n')
    with pytest.raises(ValueError, match="unknown config key .world.bogus."):
        load_world_config(p)
    with pytest.raises(ValueError, match="not found"):
        load_world_config("nope")
    cfg = load_world_config("dynamic")
    assert cfg.n_peds == (10, 20) and cfg.lidar.beams == 720
    with pytest.raises(ValueError, match="unknown env type"):
        make_scenario("moon", 0)


def test_custom_config_changes_scenario():
    cfg = dataclasses.replace(load_world_config("dynamic"), n_peds=(20, 20))
    assert make_scenario("dynamic", 1, cfg).peds.count == 20


def test_pedestrians_walk_and_stay_inside():
    sc = make_scenario("dynamic", 7)
    model = PedestrianModel(sc)
    p0 = sc.peds.positions.copy()
    for _ in range(200):  # 10 s
        model.step(0.05, robot_xy=sc.start[:2], robot_vel=(0.0, 0.0))
    p1 = sc.peds.positions
    assert np.mean(np.hypot(*(p1 - p0).T) > 0.5) > 0.8  # they move
    xmin, ymin, xmax, ymax = sc.bounds
    assert np.all((p1[:, 0] > xmin) & (p1[:, 0] < xmax) & (p1[:, 1] > ymin) & (p1[:, 1] < ymax))
    speed = np.hypot(*sc.peds.velocities.T)
    assert np.all(speed <= 1.3 * sc.peds.pref_speed + 1e-9)
    # they keep clear of the (standing) robot
    assert np.min(np.hypot(p1[:, 0] - sc.start[0], p1[:, 1] - sc.start[1]) - sc.peds.radius) > 0.0


def test_corridor_flows_shuttle():
    sc = make_scenario("corridor", 3)
    flow = sc.peds.behaviour == 1
    assert flow.any()
    model = PedestrianModel(sc)
    xs = []
    for _ in range(600):
        model.step(0.05)
        xs.append(sc.peds.positions[flow, 0].copy())
    xs = np.array(xs)
    assert np.all(xs.max(axis=0) - xs.min(axis=0) > 4.0)  # they walk the corridor's length


def test_walls_with_a_free_end_get_a_thickness_the_lidar_sees_end_on():
    """A zero-width wall seen end-on is invisible to a ray-cast LiDAR (the beams either side of its tip pass
    it); with ``wall_thickness`` a wall with a free end is a rectangle, and its end is seen."""
    from hdlrm.sim_bridge.fast.vec_env import cast_lidar
    from hdlrm.sim_bridge.worlds.config import world_config_from_dict
    from hdlrm.sim_bridge.worlds.geometry import box_segments, thicken_free_walls

    seg = np.array([[0.0, 0.0, 2.0, 0.0]])
    rect = thicken_free_walls(seg, 0.1)
    assert rect.shape == (4, 4)
    assert {tuple(np.round(p, 9)) for p in rect.reshape(-1, 2)} == {(0.0, 0.05), (2.0, 0.05), (2.0, -0.05),
                                                                    (0.0, -0.05)}
    square = box_segments(np.array([[0.0, 0.0, 1.0, 1.0, 0.3]]))  # joined at both ends: unchanged
    assert np.array_equal(thicken_free_walls(square, 0.1), square)
    door = thicken_free_walls(np.array([[0.0, 0.0, 2.0, 0.0], [3.0, 0.0, 5.0, 0.0]]), 0.1)
    xs = door[:, [0, 2]]
    assert xs[xs < 2.5].max() == 2.0 and xs[xs > 2.5].min() == 3.0  # the door keeps its 1 m
    # a wall ending on another's side: its far end is free (thickened), the wall it meets is not
    tee = thicken_free_walls(np.array([[0.0, 0.0, 4.0, 0.0], [2.0, 0.0, 2.0, 1.0]]), 0.1)
    assert len(tee) == 4 + 4  # both have a free end here: the long one's two tips, the stem's top
    closed = np.concatenate([box_segments(np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])), [[0.0, -2.0, 0.0, 2.0]]])
    assert len(thicken_free_walls(closed, 0.1)) == len(closed)  # a divider from wall to wall: no free end
    assert np.array_equal(thicken_free_walls(seg, 0.0), seg)

    base = dataclasses.replace(make_scenario("dynamic", 0), cylinders=np.zeros((0, 3)))
    pose = (2.5, 0.01, np.pi)  # 0.5 m from the tip at x = 2, facing it, 1 cm off the wall's line
    no_peds = (np.zeros((0, 2)), np.zeros(0))
    thin = cast_lidar(dataclasses.replace(base, walls=seg), pose, *no_peds)
    thick = cast_lidar(dataclasses.replace(base, walls=rect), pose, *no_peds)
    ahead = 360  # beam 360 points along the heading (angle_min = -pi)
    assert thick[ahead] == pytest.approx(0.5, abs=1e-6)
    # the zero-width wall: nothing straight ahead, and its nearest return is 7 cm beyond the tip, on its side
    assert thin[ahead] == np.inf and thin.min() > 0.57

    with pytest.raises(ValueError, match="wall_thickness"):
        world_config_from_dict({"world": {"env_type": "semi", "wall_thickness": 0.7}})
    assert load_world_config("semi").wall_thickness == 0.1
