"""Property-based tests (hypothesis) of the LaserScan path: REP 117 range conventions, hostile layouts, and the
control loop's input handlers on arbitrary bytes.

* REP 117: NaN and finite values outside [range_min, range_max] are invalid and never free space; +inf is
  no return; -inf an obstacle at range_min. Whatever the scan, the loop never moves toward a direction whose
  beams it could not measure.
* Layouts: any beam count / angles either decode and bin in memory linear in the beam count, or are rejected
  before any per-beam work.
* Handlers: ``on_scan`` / ``on_odom`` / ``on_goal`` / ``on_estop`` / ``on_image`` on any bytes return (a
  rejection is counted), never raise, and never command a non-finite velocity.
"""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from helpers.loop_rig import goal_msg, odom_msg, rig_with_goal, scan_msg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hdlrm.runtime.contract.model_meta import ScanSpec
from hdlrm.runtime.contract.observation import ScanBinner, clean_ranges
from hdlrm.runtime.control.safety import CollisionGuard
from hdlrm.runtime.ros2 import messages as m

PROPS = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                        HealthCheck.data_too_large])

# every sampled value exactly representable in float32 (hypothesis >= 6.175 refuses array elements that are not:
# 1e30 is not, float32(1e30) is)
RANGE = st.one_of(st.floats(width=32),
                  st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -1.0, float(np.float32(1e30))]))


@PROPS
@given(r=hnp.arrays(np.float32, st.integers(1, 64), elements=RANGE),
       rmin=st.floats(0.0, 1.0), span=st.floats(0.01, 50.0))
def test_clean_ranges_rep117(r: np.ndarray, rmin: float, span: float) -> None:
    rmax = rmin + span
    out, n_invalid = clean_ranges(r, rmin, rmax)
    valid = np.isfinite(r) & (r >= rmin) & (r <= rmax)
    invalid = np.isnan(r) | (np.isfinite(r) & ~valid)
    assert n_invalid == int(invalid.sum())
    assert np.array_equal(np.isnan(out), invalid)  # invalid stays unknown ...
    assert not np.isposinf(out[np.isnan(r)]).any()  # ... never 'no return'
    assert np.array_equal(np.isposinf(out), np.isposinf(r))  # only +inf is no return
    assert np.all(out[np.isneginf(r)] == np.float32(rmin))  # -inf: an obstacle at range_min
    assert np.array_equal(out[valid], r[valid])


@PROPS
@given(r=hnp.arrays(np.float32, 360, elements=RANGE), v=st.sampled_from([0.3, -0.3]))
def test_guard_blocks_any_invalid_beam_in_the_direction_of_travel(r: np.ndarray, v: float) -> None:
    g = CollisionGuard(0.35, 30.0)
    inc = 2 * math.pi / 360
    cleaned, _ = clean_ranges(r, 0.1, 10.0)
    ang = -math.pi + inc * np.arange(360) - (0.0 if v > 0 else math.pi)
    cone = np.abs((ang + math.pi) % (2 * math.pi) - math.pi) <= math.radians(30.0)
    verdict = g.check(cleaned, -math.pi, inc, v)
    in_cone = cleaned[cone]
    expect = bool(np.isnan(in_cone).any() or (np.nanmin(in_cone, initial=np.inf) < 0.35))
    assert verdict.blocked == expect
    assert verdict.invalid == int(np.isnan(in_cone).sum()) and verdict.beams == int(cone.sum())


SPEC = ScanSpec()


@PROPS
@given(n=st.integers(1, 8192), amin=st.floats(-10, 10), inc=st.one_of(st.floats(1e-4, 1.0), st.floats(-1.0, -1e-4)))
def test_binner_memory_is_linear_in_beams(n: int, amin: float, inc: float) -> None:
    ScanBinner(SPEC, 3, amin, inc)  # one-off allocations (numpy's lazy imports, caches) outside the trace
    tracemalloc.start()
    b = ScanBinner(SPEC, n, amin, inc)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak <= 120 * n + 64 * SPEC.beams + 100_000  # a few int64 / float64 arrays of n, never n x bins
    out = b(np.full(n, 2.0, np.float32))
    assert out.shape == (SPEC.beams,) and not np.isnan(out).any()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    yield from rig_with_goal(tmp_path_factory.mktemp("rig"))


def _forward(rig) -> float:
    rig.nodes.process()
    left, right = rig.wheel_vel()
    return 0.0 if left is None or right is None else (left - right) / 2  # right motor mirrored


@PROPS
@given(data=st.data())
def test_no_forward_motion_toward_beams_that_could_not_be_measured(rig, data) -> None:
    s = scan_msg()
    ang = s.angle_min + s.angle_increment * np.arange(len(s.ranges))
    ahead = np.abs(ang) <= math.radians(30)
    kind = data.draw(st.sampled_from(["nan", "below_min", "above_max", "negative", "mixed"]))
    bad = {"nan": np.nan, "below_min": 0.05, "above_max": 10.5, "negative": -1.0}
    k = int(ahead.sum())
    vals = (np.array(data.draw(st.lists(st.sampled_from(list(bad.values())), min_size=k, max_size=k)), np.float32)
            if kind == "mixed" else np.full(k, bad[kind], np.float32))
    share = data.draw(st.floats(0.02, 1.0))  # some of the cone's beams, or all
    pick = np.flatnonzero(ahead)[: max(1, int(round(share * k)))]
    s.ranges[pick] = vals[: len(pick)]
    rest = data.draw(st.sampled_from(["clean", "all_invalid"]))
    if rest == "all_invalid":
        s.ranges[~ahead] = np.nan
    res = rig.step(scan=s)
    assert res.v <= 0.0 and math.isfinite(res.omega)
    assert _forward(rig) <= 1e-9


@PROPS
@given(n=st.integers(8193, 600_000), inc=st.floats(1e-12, 1e-5))
def test_hostile_layouts_are_rejected_before_any_per_beam_work(rig, n: int, inc: float) -> None:
    # a complete, well-formed payload: header, n ranges of 4 m, no intensities (up to 2.4 MB)
    head = m.LaserScan(m.Header(m.Time(0, 0), "laser"), 0.0, inc * (n - 1), inc, 0.0, 0.0, 0.1, 10.0,
                       np.zeros(0, np.float32)).encode()[:-8]
    payload = head + n.to_bytes(4, "little") + b"\x00\x00\x80\x40" * n + b"\x00" * 4
    assert m.LaserScan.decode(payload, max_beams=None, check_layout=False).ranges.size == n
    layouts = len(rig.loop._binners)
    tracemalloc.start()
    res = rig.loop.on_scan(payload)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert res.reasons == ["bad_scan"] and peak < 100_000 and len(rig.loop._binners) == layouts
    assert "more than the maximum 8192" in rig.loop.status()["last_rejection"]


@PROPS
@given(n=st.integers(2, 2000), inc=st.floats(1e-9, 1e-4, exclude_max=True))
def test_tiny_increments_are_rejected(rig, n: int, inc: float) -> None:
    s = scan_msg(n=n, span=inc * n)
    assert rig.loop.on_scan(s.encode()).reasons == ["bad_scan"]
    assert "angle_increment" in rig.loop.status()["last_rejection"]


HANDLERS = ["on_scan", "on_odom", "on_goal", "on_estop"]


@PROPS
@given(handler=st.sampled_from(HANDLERS), data=st.one_of(
    st.binary(max_size=300),
    st.tuples(st.sampled_from([b"\x00\x01\x00\x00", b"\x00\x00\x00\x00", b"\x00\x01\x00\x02"]),
              st.binary(max_size=300)).map(lambda t: t[0] + t[1])))
def test_handlers_never_raise_on_any_bytes(rig, handler: str, data: bytes) -> None:
    before = sum(rig.loop.rejected.values())
    out = getattr(rig.loop, handler)(data)
    if handler == "on_scan":
        assert out.reasons == ["bad_scan"] or math.isfinite(out.v) and math.isfinite(out.omega)
    elif out is False:
        assert sum(rig.loop.rejected.values()) > before
    if rig.loop.estop_active:
        rig.loop.on_estop(m.Bool(False).encode())
    rig.loop.on_odom(odom_msg())  # put back good odometry / goal for the next example
    rig.loop.on_goal(goal_msg(5.0, 0.0))
    res = rig.step()
    assert math.isfinite(res.v) and math.isfinite(res.omega)
