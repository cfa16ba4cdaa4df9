"""World configuration: the parameters of one world type, loaded from ``envs/<type>.toml`` by the shared
strict loader (:mod:`hdlrm.runtime.contract.config_loader`: unknown keys with suggestions, no coercion of
strings to booleans or floats to integers, ``base = "other.toml"`` inheritance). docs/worlds.md documents
every key; ``sim_bridge/worlds/envs/semi.toml`` shows each with its default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from hdlrm.runtime.contract import config_loader
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.contract.robot import RobotDescription, robot_from_dict

#: Pedestrian behaviour codes (Pedestrians.behaviour). CROSS and RVO walk to one fixed goal and stop there
#: (the crowd-crossing worlds): CROSS by social force, RVO by reciprocal velocity obstacles.
SOCIAL, FLOW, WAYPOINT, CROSS, RVO = 0, 1, 2, 3, 4
BEHAVIOURS = {"social": SOCIAL, "flow": FLOW, "waypoint": WAYPOINT, "cross": CROSS, "rvo": RVO}

#: The config files of the built-in world types.
ENVS_DIR = Path(__file__).with_name("envs")

#: Sections of a world file; [pedestrians] keys are WorldConfig's ``ped_*`` fields without the prefix.
SECTIONS = ("world", "robot", "lidar", "pedestrians")


@dataclass(frozen=True)
class LidarSpec:
    """Full-circle 2D LiDAR at the robot centre; angle_increment = 2 pi / beams, counter-clockwise."""

    beams: int = 720
    angle_min: float = -math.pi
    range_min: float = 0.1
    range_max: float = 10.0
    noise_std: float = 0.01  # m, Gaussian on every return
    dropout: float = 0.0  # probability a beam reports 'no return' (+inf)

    @property
    def angle_increment(self) -> float:
        return 2 * math.pi / self.beams

    @property
    def angle_max(self) -> float:
        return self.angle_min + 2 * math.pi


@dataclass
class WorldConfig:
    """Parameters of one environment type. (lo, hi) pairs are sampled uniformly per scenario.

    Loaded from sim_bridge/worlds/envs/<type>.toml (see :func:`load_world_config`); every field documented there.
    """

    env_type: str = "semi"
    width: tuple[float, float] = (10.0, 12.0)
    height: tuple[float, float] = (10.0, 12.0)
    # static clutter
    n_boxes: tuple[int, int] = (0, 0)
    box_half: tuple[float, float] = (0.2, 0.6)
    n_cylinders: tuple[int, int] = (0, 0)
    cylinder_radius: tuple[float, float] = (0.15, 0.35)
    n_partial_walls: tuple[int, int] = (0, 0)
    partial_wall_length: tuple[float, float] = (1.5, 4.0)
    # structured: rooms either side of a central corridor
    rooms_per_side: tuple[int, int] = (2, 3)
    corridor_width: tuple[float, float] = (1.6, 2.2)
    door_width: tuple[float, float] = (1.0, 1.3)
    # corridor type: corridor length is `width`, its width is `corridor_width`
    # maze
    maze_cells: tuple[int, int] = (4, 5)
    maze_cell_size: tuple[float, float] = (1.8, 2.2)
    maze_extra_openings: float = 0.2
    # hall
    pillar_spacing: tuple[float, float] = (2.5, 3.5)
    pillar_radius: tuple[float, float] = (0.2, 0.35)
    # crowd crossing (circle_crossing, square_crossing; CrowdNav's test protocol): the robot crosses from
    # (0, -crowd_radius) to (0, +crowd_radius) about the room centre
    crowd_radius: float = 4.0  # circle radius; also the robot's start/goal distance from the centre
    crowd_square_width: float = 10.0  # square crossing: people start and end in [-w/2, w/2]^2 halves
    crowd_position_noise: float = 0.5  # circle crossing: +- uniform noise on start positions (m)
    crowd_min_gap: float = 0.2  # start/goal of a person at least r_a + r_b + this from every other agent's
    crowd_room_margin: float = 3.0  # walls this far beyond the crowd's extent (the LiDAR sees a room)
    # pedestrians
    n_peds: tuple[int, int] = (0, 0)
    ped_speed: tuple[float, float] = (0.3, 1.5)
    ped_radius: tuple[float, float] = (0.2, 0.3)
    ped_behaviours: dict[str, float] = field(default_factory=lambda: {"social": 1.0})
    ped_robot_awareness: float = 1.0  # 0: pedestrians ignore the robot, 1: treat it as a pedestrian
    ped_height: float = 1.75
    # episode
    start_goal_distance: tuple[float, float] = (3.0, 9.0)
    max_path_ratio: float = 1.5  # reject start/goal pairs whose shortest path > ratio * straight line
    spawn_clearance: float = 0.3  # extra free space around start and goal beyond the robot radius
    ped_spawn_distance: float = 1.5  # pedestrians start at least this far from the robot start
    goal_tolerance: float = 0.3
    time_limit_factor: float = 3.0  # time limit = factor * shortest_path / v_max ...
    time_limit_min_s: float = 15.0  # ... but at least this
    obstacle_height: float = 1.0
    #: Thickness (m) of every wall segment with a free end (free-standing pieces, door jambs, maze walls'
    #: tips): such a segment becomes a rectangle this wide (geometry.thicken_free_walls); 0 = the zero-width
    #: segments of before 2026-12-17, whose tips the LiDAR cannot see end-on. Range [0, 0.5].
    wall_thickness: float = 0.1
    grid_resolution: float = 0.2
    robot: RobotDescription = field(default_factory=RobotDescription)
    lidar: LidarSpec = field(default_factory=LidarSpec)


def _pedestrian_keys(table: dict[str, Any]) -> dict[str, Any]:
    """[pedestrians] keys -> WorldConfig field names (``speed`` -> ``ped_speed``; ``n_peds`` as is)."""
    known = {f.name for f in fields(WorldConfig) if f.name.startswith("ped_") or f.name == "n_peds"}
    short = sorted({k.removeprefix("ped_") if k != "n_peds" else k for k in known})
    out = {}
    for k, v in table.items():
        name = k if k.startswith("ped_") or k == "n_peds" else f"ped_{k}"
        if name not in known:
            raise config_loader.unknown_key_error("pedestrians", k, short)
        out[name] = v
    return out


def _world_robot(table: dict[str, Any]) -> RobotDescription:
    """[robot]: keys of the robot description (deploy/robot.toml names) that this world changes; none =
    the shipped robot."""
    try:
        return robot_from_dict(table, prefix="robot")
    except ConfigError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith("robot") else f"robot: {msg}") from None


def world_config_from_dict(data: dict[str, Any]) -> WorldConfig:
    """A :class:`WorldConfig` from the tables of a world file (``[world]``, ``[robot]``, ``[lidar]``,
    ``[pedestrians]``); raises :class:`ConfigError` naming the key."""
    for k in data:
        if k not in SECTIONS:
            raise config_loader.unknown_key_error("", k, list(SECTIONS))
    for k in SECTIONS:
        if not isinstance(data.get(k, {}), dict):
            raise ConfigError(f"[{k}] must be a table")
    world = dict(data.get("world", {}))
    world.update(_pedestrian_keys(data.get("pedestrians", {})))
    robot = _world_robot(data.get("robot", {}))
    lidar = config_loader.from_dict(LidarSpec, data.get("lidar", {}), prefix="lidar")
    for k in ("robot", "lidar"):
        if k in world:
            raise ConfigError(f"world.{k}: give the [{k}] section instead")
    cfg: WorldConfig = replace(config_loader.from_dict(WorldConfig, world, prefix="world"), robot=robot, lidar=lidar)
    if not 0.0 <= cfg.wall_thickness <= 0.5:
        raise ConfigError(f"world.wall_thickness = {cfg.wall_thickness}: outside [0, 0.5] m")
    bad = sorted(set(cfg.ped_behaviours) - set(BEHAVIOURS))
    if bad:
        raise ConfigError(f"pedestrians.behaviours: unknown behaviour(s) {bad} (known: {', '.join(BEHAVIOURS)})")
    from hdlrm.sim_bridge.worlds.registry import world_type  # registry -> layouts -> this module

    world_type(cfg.env_type)  # the layout generator must be registered
    return cfg


def load_world_config(env_type_or_path: str | Path) -> WorldConfig:
    """A registered world type's config file, or a TOML path, as a :class:`WorldConfig`.

    Raises :class:`ConfigError` (a ``ValueError``) with the file name and the key."""
    from hdlrm.sim_bridge.worlds.registry import registered_worlds

    worlds = registered_worlds()
    p = worlds[str(env_type_or_path)].config if str(env_type_or_path) in worlds else Path(env_type_or_path)
    if not p.is_file():
        raise ConfigError(f"world config '{env_type_or_path}' not found (types: {', '.join(worlds)})")
    data = config_loader.load_toml(p)
    try:
        return world_config_from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"{p.name}: {e}") from None


_CONFIG_CACHE: dict[str, WorldConfig] = {}


def default_config(env_type: str) -> WorldConfig:
    """The config file of a registered world type, loaded once (treat the result as read-only)."""
    if env_type not in _CONFIG_CACHE:
        _CONFIG_CACHE[env_type] = load_world_config(env_type)
    return _CONFIG_CACHE[env_type]
