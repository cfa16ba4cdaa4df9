"""Vectorised 2D geometry of the worlds: segment distances and crossings, box edges, static clearance.

Walls are segments ``(M, 4)`` = x1, y1, x2, y2; boxes ``(B, 5)`` = cx, cy, half_x, half_y, yaw; cylinders
``(K, 3)`` = x, y, radius. Used by scenario generation, the fast simulator, the planners and the pybullet world.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def point_segment_distance(px: np.ndarray, py: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distance from points (...,) to segments (M, 4): returns (..., M)."""
    px = np.asarray(px)[..., None]
    py = np.asarray(py)[..., None]
    x1, y1, x2, y2 = segs[:, 0], segs[:, 1], segs[:, 2], segs[:, 3]
    dx, dy = x2 - x1, y2 - y1
    ll = dx * dx + dy * dy
    t = np.clip(((px - x1) * dx + (py - y1) * dy) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    out: np.ndarray = np.hypot(px - (x1 + t * dx), py - (y1 + t * dy))
    return out


def _orient(ax: Any, ay: Any, bx: Any, by: Any, cx: Any, cy: Any) -> Any:
    """Twice the signed area of triangle a-b-c (> 0: c left of a->b)."""
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def _properly_cross(ax1: Any, ay1: Any, ax2: Any, ay2: Any, bx1: Any, by1: Any, bx2: Any, by2: Any) -> Any:
    """Segments a and b (broadcast arrays of end points) cross at an interior point of both."""
    return ((_orient(ax1, ay1, ax2, ay2, bx1, by1) * _orient(ax1, ay1, ax2, ay2, bx2, by2) < 0)
            & (_orient(bx1, by1, bx2, by2, ax1, ay1) * _orient(bx1, by1, bx2, by2, ax2, ay2) < 0))


def segment_segment_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Min distance between segments a (J, 4) and b (M, 4): (J, M)."""
    if len(a) == 0 or len(b) == 0:
        return np.full((len(a), len(b)), np.inf)
    d = np.minimum(
        np.minimum(point_segment_distance(a[:, 0], a[:, 1], b), point_segment_distance(a[:, 2], a[:, 3], b)),
        np.minimum(
            point_segment_distance(b[:, 0], b[:, 1], a).T, point_segment_distance(b[:, 2], b[:, 3], a).T
        ),
    )
    # proper crossings have distance 0
    ax1, ay1, ax2, ay2 = (a[:, i, None] for i in range(4))
    bx1, by1, bx2, by2 = (b[None, :, i] for i in range(4))
    return np.where(_properly_cross(ax1, ay1, ax2, ay2, bx1, by1, bx2, by2), 0.0, d)


def segments_cross(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Does segment p-q (..., 2) properly cross any wall (..., M, 4)? -> (...,) bool."""
    px, py = p[..., 0:1], p[..., 1:2]
    qx, qy = q[..., 0:1], q[..., 1:2]
    x1, y1, x2, y2 = walls[..., 0], walls[..., 1], walls[..., 2], walls[..., 3]
    out: np.ndarray = _properly_cross(px, py, qx, qy, x1, y1, x2, y2).any(axis=-1)
    return out


def box_segments(boxes: np.ndarray) -> np.ndarray:
    """(B, 5) boxes -> (4B, 4) edge segments, counter-clockwise (outward normal on each edge's right)."""
    if len(boxes) == 0:
        return np.zeros((0, 4))
    cx, cy, hx, hy, yaw = (boxes[:, i] for i in range(5))
    c, s = np.cos(yaw), np.sin(yaw)
    corners = []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        corners.append(np.stack([cx + c * sx * hx - s * sy * hy, cy + s * sx * hx + c * sy * hy], axis=-1))
    segs = [np.concatenate([corners[k], corners[(k + 1) % 4]], axis=-1) for k in range(4)]
    return np.stack(segs, axis=1).reshape(-1, 4)


def free_wall_ends(walls: np.ndarray) -> np.ndarray:
    """(M, 4) wall segments -> (M, 2) bool: is the segment's first / second end free, i.e. on no other segment?
    Zero-length segments (a batch's padding) have no free end and join nothing."""
    walls = np.asarray(walls, dtype=np.float64).reshape(-1, 4)
    m = len(walls)
    real = np.hypot(walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1]) > 0.0
    ends = np.concatenate([walls[:, :2], walls[:, 2:]])  # (2M, 2): every segment's first ends, then its second
    d = point_segment_distance(ends[:, 0], ends[:, 1], walls)  # (2M, M)
    d[:, ~real] = np.inf
    own = np.concatenate([np.arange(m), np.arange(m)])
    d[np.arange(2 * m), own] = np.inf  # a segment's own ends are on it
    free = (d.min(axis=1, initial=np.inf) > 1e-6).reshape(2, m).T
    free &= real[:, None]
    out: np.ndarray = free
    return out


def thicken_free_walls(walls: np.ndarray, thickness: float) -> np.ndarray:
    """(M, 4) wall segments -> the same walls with every segment that has a free end (an end on no other
    segment: a free-standing wall piece, a door jamb, a maze wall's tip) replaced by the four edges of a
    rectangle ``thickness`` wide, centred on the segment and spanning exactly its length.

    A zero-thickness segment seen end-on is invisible to a ray-cast LiDAR: the beams either side of its tip
    pass it, so the robot "sees" the wall only far along its side, if at all, and drives into its end (most of
    the shield's remaining wall contacts in semi and structured were such tips, docs/worlds.md). Real walls
    have a thickness, and a LiDAR sees their ends. Segments joined at both ends (room outlines, box edges)
    stay as they are: nothing can see their ends. Door openings keep their width (the rectangle does not
    reach past the segment's ends)."""
    walls = np.asarray(walls, dtype=np.float64).reshape(-1, 4)
    if thickness <= 0.0 or len(walls) == 0:
        return walls
    free = free_wall_ends(walls).any(axis=1)
    if not free.any():
        return walls
    length = np.hypot(walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1])
    w = walls[free]
    u = (w[:, 2:] - w[:, :2]) / length[free, None]
    n = np.stack([-u[:, 1], u[:, 0]], axis=1) * (0.5 * thickness)
    a, b = w[:, :2] + n, w[:, 2:] + n
    c, e = w[:, 2:] - n, w[:, :2] - n
    rect = np.stack([np.concatenate([a, b], 1), np.concatenate([b, c], 1), np.concatenate([c, e], 1),
                     np.concatenate([e, a], 1)], axis=1).reshape(-1, 4)
    return np.concatenate([walls[~free], rect])


def inside_boxes(px: np.ndarray, py: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(...,) bool: point inside any box grown by margin."""
    if len(boxes) == 0:
        return np.zeros(np.shape(px), bool)
    cx, cy, hx, hy, yaw = (boxes[:, i] for i in range(5))
    dx, dy = np.asarray(px)[..., None] - cx, np.asarray(py)[..., None] - cy
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    out: np.ndarray = np.any((np.abs(lx) <= hx + margin) & (np.abs(ly) <= hy + margin), axis=-1)
    return out


def static_clearance(px: np.ndarray, py: np.ndarray, walls: np.ndarray, cylinders: np.ndarray,
                     boxes: np.ndarray) -> np.ndarray:
    """Distance from points to the nearest static obstacle surface (0 inside a box or cylinder)."""
    d = np.full(np.shape(px), np.inf)
    if len(walls):
        d = np.minimum(d, point_segment_distance(px, py, walls).min(axis=-1))
    if len(cylinders):
        dc = np.hypot(np.asarray(px)[..., None] - cylinders[:, 0], np.asarray(py)[..., None] - cylinders[:, 1])
        d = np.minimum(d, (dc - cylinders[:, 2]).min(axis=-1))
    d = np.where(inside_boxes(px, py, boxes), 0.0, d)
    out: np.ndarray = np.maximum(d, 0.0)
    return out

