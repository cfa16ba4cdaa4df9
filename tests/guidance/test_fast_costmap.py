"""The separable obstacle distance and the pool-before-inflate costmap give exactly the arrays of the
per-offset construction they replaced (the fast simulator's map guidance depends on identical costmaps)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdlrm.runtime.guidance.costmap import (
    Costmap,
    GridGeometry,
    coarsen,
    disc_offsets,
    obstacle_distance,
    planning_costmap,
    planning_costmap_from_occupied,
)


def per_offset_distance(occupied: np.ndarray, max_cells: float) -> np.ndarray:
    """The previous construction: one shifted write per offset of the disc, far to near."""
    h, w = occupied.shape
    dist = np.full((h, w), np.float32(max_cells), dtype=np.float32)
    if not occupied.any():
        return dist
    for di, dj, d in sorted(disc_offsets(max_cells), key=lambda o: -o[2]):
        if d >= max_cells or abs(di) >= h or abs(dj) >= w:
            continue
        src = occupied[max(0, -di): h - max(0, di), max(0, -dj): w - max(0, dj)]
        dst = dist[max(0, di): h - max(0, -di), max(0, dj): w - max(0, -dj)]
        np.copyto(dst, np.float32(d), where=src)
    return dist


@pytest.mark.parametrize("max_cells", [0.6 / 0.1, 5.0, 2.5, 1.0, 0.5, 0.6 / 0.05, 3.3])
@pytest.mark.parametrize("shape", [(37, 53), (5, 80), (64, 3)])
def test_separable_distance_equals_the_per_offset_one(max_cells: float, shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(int(max_cells * 100) + shape[0])
    for density in (0.0, 0.01, 0.1, 0.6):
        occ = rng.random(shape) < density
        np.testing.assert_array_equal(obstacle_distance(occ, max_cells), per_offset_distance(occ, max_cells))
        # obstacles in one patch only (an online map early on: the bounding-box shortcut)
        patch = np.zeros(shape, bool)
        h, w = shape
        patch[h // 3: h // 3 + 4, w // 2: w // 2 + 5] = occ[h // 3: h // 3 + 4, w // 2: w // 2 + 5] | (density == 0.6)
        np.testing.assert_array_equal(obstacle_distance(patch, max_cells), per_offset_distance(patch, max_cells))


@pytest.mark.parametrize("res, plan_res", [(0.1, 0.2), (0.1, 0.3), (0.05, 0.2), (0.1, 0.0), (0.1, 0.1)])
def test_pooled_planning_costmap_equals_coarsened_inflation(res: float, plan_res: float) -> None:
    rng = np.random.default_rng(7)
    for h, w in ((41, 67), (80, 80), (13, 9)):
        geo = GridGeometry(-1.0, 2.0, res, w, h)
        data = np.where(rng.random((h, w)) < 0.04, 100, 0).astype(np.int8)
        data[rng.random((h, w)) < 0.1] = -1
        for unknown_is_free in (True, False):
            fine = Costmap.from_occupancy(data, geo, 0.22, 0.6, unknown_is_free=unknown_is_free)
            factor = 1 if plan_res <= 0 else max(1, round(plan_res / res))
            ref = coarsen(fine, factor)
            got = planning_costmap(data, geo, 0.22, 0.6, plan_res, unknown_is_free=unknown_is_free)
            assert got.geometry == ref.geometry
            np.testing.assert_array_equal(got.blocked, ref.blocked)
            np.testing.assert_array_equal(got.cost, ref.cost)
            assert got.cost.dtype == ref.cost.dtype == np.float32
            assert got.occupied is not None and ref.occupied is not None
            np.testing.assert_array_equal(got.occupied, ref.occupied)


def test_costmap_from_a_mask_rejects_a_wrong_shape_and_handles_an_empty_map() -> None:
    geo = GridGeometry(0.0, 0.0, 0.1, 20, 10)
    with pytest.raises(ValueError, match="shape"):
        planning_costmap_from_occupied(np.zeros((20, 10), bool), geo, 0.22, 0.6, 0.2)
    cm = planning_costmap_from_occupied(np.zeros((10, 20), bool), geo, 0.22, 0.6, 0.2)
    assert cm.blocked.shape == (5, 10) and not cm.blocked.any() and (cm.cost == 1.0).all()
    assert math.isclose(cm.geometry.resolution, 0.2)


@pytest.mark.parametrize("res, plan_res", [(0.1, 0.2), (0.1, 0.3), (0.1, 0.0)])
def test_costmap_builder_windows_equal_whole_rebuilds(res: float, plan_res: float) -> None:
    from hdlrm.runtime.guidance.costmap import CostmapBuilder

    rng = np.random.default_rng(3)
    geo = GridGeometry(0.0, 0.0, res, 83, 61)
    builder = CostmapBuilder(0.22, 0.6, plan_res)
    mask = rng.random(geo.shape) < 0.03
    first = builder.build(mask, geo)
    assert builder.build(mask.copy(), geo) is first  # unchanged: the same object
    for step in range(12):
        i, j = rng.integers(0, geo.height), rng.integers(0, geo.width)
        win = mask[max(0, i - 4): i + 4, max(0, j - 4): j + 4]
        win[:] = rng.random(win.shape) < (0.3 if step % 3 else 0.0)  # obstacles appear / are cleared
        if step == 7:
            mask[0, :] = True  # a change along a whole edge
        got = builder.build(mask, geo)
        ref = planning_costmap_from_occupied(mask, geo, 0.22, 0.6, plan_res)
        assert got.geometry == ref.geometry
        np.testing.assert_array_equal(got.blocked, ref.blocked)
        np.testing.assert_array_equal(got.cost, ref.cost)
        np.testing.assert_array_equal(got.occupied, ref.occupied)
    assert builder.window_builds >= 10 and builder.full_builds == 1
    moved = GridGeometry(1.0, 0.0, res, 83, 61)  # a re-centred online map: a whole rebuild
    builder.build(mask, moved)
    assert builder.full_builds == 2
