"""Every registered world keeps today's RNG stream: scenarios for fixed seeds hash to digests recorded from the
code before the worlds were split into modules and a registry (commit c674e6b). A changed digest means a changed
scenario for a seed that training runs and the published results use.

With ``wall_thickness = 0`` every world still gives exactly those scenarios (the geometry every result before
2026-12-17 was measured on); the default thickness changes only the worlds with free wall ends, whose new
scenarios are pinned in :data:`PINNED_THICK` (docs/worlds.md, "Wall thickness")."""

from __future__ import annotations

import hashlib
from dataclasses import replace

import numpy as np
import pytest

from hdlrm.sim_bridge.worlds import ENV_TYPES, default_config, make_scenario

SEEDS = (0, 1, 7, 1_000_000, 1_000_042)

#: Recorded with the pre-split scenario.py (first 16 hex digits of the sha256 below).
PINNED = {
    "structured": ("074fef3b10c442e3", "260612774acac4ad", "69e31b863512f867", "e60faaebf1e3e6ba", "2fce48d10453aaa1"),
    "semi": ("97b3db13a2e161a4", "56ba6b40b66a35a4", "bee7dd33228f4fda", "c67a347a7292324f", "2d7ddc45097722fe"),
    "dynamic": ("e7d854b70991ebb7", "1e1d76f1869a0618", "b695e62bc2bda0c7", "6b4dd6b63775f74a", "4969caa74eda02e4"),
    "corridor": ("dd84d83c585f29a7", "16db757e8848889e", "af04215a496037c4", "f91d6921be1182e9", "6721385adbe4ddb6"),
    "hall": ("11335c4d63295c50", "3e8f6c81605f68de", "b3534fb71373131b", "8a000c8b699b2728", "b062ad1a4a67f6eb"),
    "maze": ("c988bf36faab5152", "0bf9b8e107030d8c", "9dd190ad93890b5b", "9f31d990abf1a3d6", "0d80a8a1e04d31b7"),
    # the crowd crossings (issue 12), recorded when they were added
    "circle_crossing": ("cb127e2d22b98367", "15aee972d79629d1", "b855d025dc404538", "a1c7cb1d16da445e",
                        "53b71f6db8b06ddd"),
    "square_crossing": ("dd509e0dff09c19a", "0753b2dae3710280", "b1354628102a4902", "f7de1412f4e2920a",
                        "9635456a7f8c4fef"),
}

#: The worlds with free wall ends at the default ``wall_thickness`` (0.1 m), recorded when it was introduced;
#: every other world's default scenarios are the PINNED ones.
PINNED_THICK = {
    "structured": ("63b5b6c1c6b9c44e", "69f608c1fccb2eaf", "47a86deaf5ea3cea", "662ab280c6c0949d", "8a458f702deb72bc"),
    "semi": ("bc38187dfe54624c", "776a852cd7a51889", "ef0a68d7fb8c8f11", "bfe5cfd4dc63a7b2", "dc888f43e726be31"),
    "maze": ("c5a4535f601d3c5d", "f6c348d9afa6f6af", "036d4f6ec2ee1000", "cbd8cb72595d70e6", "435f7c482fa7b6c8"),
}


def _feed(h: hashlib._Hash, v: object) -> None:
    if isinstance(v, np.ndarray):
        h.update(f"{v.dtype.str}{v.shape}".encode())
        h.update(np.ascontiguousarray(v).tobytes())
    elif isinstance(v, tuple | list):
        h.update(b"(")
        for x in v:
            _feed(h, x)
        h.update(b")")
    elif isinstance(v, float):
        h.update(float(v).hex().encode())
    else:
        h.update(repr(v).encode())


def scenario_digest(sc) -> str:
    """Hash of everything a simulator builds from: geometry, pedestrians, start/goal, path, goal field."""
    h = hashlib.sha256()
    for name in ("env_type", "seed", "walls", "boxes", "cylinders", "start", "goal", "shortest_path_length",
                 "bounds", "obstacle_height", "time_limit_s", "goal_tolerance", "ped_robot_awareness",
                 "ped_goal_points", "goal_field", "grid_origin", "grid_resolution", "path"):
        h.update(name.encode())
        _feed(h, getattr(sc, name))
    for name in ("positions", "velocities", "radius", "pref_speed", "goals", "behaviour", "waypoints", "height"):
        h.update(name.encode())
        _feed(h, getattr(sc.peds, name))
    return h.hexdigest()[:16]


def test_every_env_type_is_pinned():
    assert set(PINNED) == set(ENV_TYPES)


@pytest.mark.parametrize("env_type", sorted(PINNED))
def test_scenarios_are_byte_identical_to_the_recorded_ones(env_type):
    assert tuple(scenario_digest(make_scenario(env_type, s)) for s in SEEDS) == PINNED_THICK.get(env_type,
                                                                                                 PINNED[env_type])


@pytest.mark.parametrize("env_type", sorted(PINNED))
def test_zero_wall_thickness_gives_the_scenarios_of_before(env_type):
    thin = replace(default_config(env_type), wall_thickness=0.0)
    assert tuple(scenario_digest(make_scenario(env_type, s, thin)) for s in SEEDS) == PINNED[env_type]
