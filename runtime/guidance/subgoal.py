"""The sub-goal: the point a look-ahead distance along the path, seen from the robot.

The policy was trained to drive to a goal it sees as (distance, bearing); handing it a point ``lookahead_m``
ahead along a global path instead turns "the goal is behind that wall" into "the goal is through that
door". The point is moved back toward the robot while the straight line to it crosses an obstacle, so
the policy is never asked to cut a corner that the path goes around.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


def project(path: np.ndarray, x: float, y: float, start: int = 0) -> tuple[int, float]:
    """(segment k, distance along it) of the point of ``path[start:]`` nearest to (x, y)."""
    a = path[start:-1]
    if len(a) == 0:
        return max(0, len(path) - 1), 0.0
    b = path[start + 1:]
    d = b - a
    ll = np.maximum((d * d).sum(axis=1), 1e-12)
    t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / ll, 0.0, 1.0)
    px, py = a[:, 0] + t * d[:, 0], a[:, 1] + t * d[:, 1]
    k = int(np.argmin(np.hypot(px - x, py - y)))
    return start + k, float(t[k] * math.sqrt(ll[k]))


def point_along(path: np.ndarray, index: int, distance: float) -> tuple[tuple[float, float], int]:
    """The point ``distance`` metres along the polyline from vertex ``index`` (the last vertex if the
    path is shorter) and the index of the segment it lies on."""
    left = distance
    for k in range(index, len(path) - 1):
        ax, ay = path[k]
        bx, by = path[k + 1]
        seg = math.hypot(bx - ax, by - ay)
        if seg >= left and seg > 0:
            f = left / seg
            return (float(ax + f * (bx - ax)), float(ay + f * (by - ay))), k
        left -= seg
    return (float(path[-1, 0]), float(path[-1, 1])), len(path) - 1


def lookahead(path: np.ndarray, x: float, y: float, lookahead_m: float, start: int = 0,
              visible: Callable[[tuple[float, float], tuple[float, float]], bool] | None = None,
              min_lookahead_m: float = 0.4) -> tuple[tuple[float, float], int]:
    """Sub-goal for a robot at (x, y) following ``path`` (K, 2): the point ``lookahead_m`` along the path from
    the path point nearest to the robot, and that point's segment index (pass it back
    as ``start`` next time so a path that loops past the robot is not short-cut). With ``visible``, the
    look-ahead shrinks (in 0.25 m steps, not below ``min_lookahead_m``) until the straight line is free."""
    if len(path) == 0:
        raise ValueError("empty path")
    k, along = project(path, x, y, start)
    d = lookahead_m
    while True:
        p, _ = point_along(path, k, along + d)
        if visible is None or d <= min_lookahead_m or visible((x, y), p):
            return p, k
        d = max(min_lookahead_m, d - 0.25)


def remaining_length(path: np.ndarray, x: float, y: float, start: int = 0) -> float:
    """Length of ``path`` from the path point nearest to (x, y) (searched from segment ``start``) to its end."""
    if len(path) < 2:
        return 0.0
    k, along = project(path, x, y, start)
    seg = np.hypot(np.diff(path[k:, 0]), np.diff(path[k:, 1]))
    return float(max(0.0, seg.sum() - along))


def state_goal(rx: np.ndarray | float, ry: np.ndarray | float, sx: np.ndarray | float, sy: np.ndarray | float,
               beyond_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """The goal point to build the policy's state from for a model with ``subgoal_distance = "path"``
    (PolicyMetadata): in the sub-goal's direction from the robot (rx, ry), at the straight distance to the
    sub-goal (sx, sy) plus ``beyond_m``, the path's cost-to-go from the sub-goal to the goal. The policy
    then sees the sub-goal's bearing and how far it still has to go, not a goal that is always 1.5 m away;
    in the open (path = straight line) that is the goal itself. A robot on its sub-goal gets the sub-goal.
    Works elementwise on arrays; non-finite ``beyond_m`` counts as 0."""
    rx, ry, sx, sy = (np.asarray(a, np.float64) for a in (rx, ry, sx, sy))
    b = np.asarray(beyond_m, np.float64)
    b = np.where(np.isfinite(b) & (b > 0), b, 0.0)
    dx, dy = sx - rx, sy - ry
    d = np.hypot(dx, dy)
    k = np.where(d > 1e-6, (d + b) / np.maximum(d, 1e-6), 1.0)
    return rx + k * dx, ry + k * dy
