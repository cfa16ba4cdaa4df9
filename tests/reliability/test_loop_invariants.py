"""Invariants of the whole control loop under input sequences nobody wrote a test for (hypothesis).

The loop (``ControlLoop`` with the shield, the collision guard, the velocity smoother and ``DiffDriveMotors``
on a python-can virtual bus, fake ODrives on the other end) is driven in fake time by generated sequences of
steps: time passing with the watchdog ticking every 20 ms (as runtime/node.py's watchdog thread does) or a
pause without ticks (SIGSTOP), then odometry (valid, km jumps, nan / inf, a bad quaternion, a wrong frame,
huge twist, arrival times repeating, going backwards or stale, header stamps repeating, old, in the future
or zero), a goal (near, at the robot, 99 m, nan, 1e12 m, a wrong frame; in some sequences a new one every
step), an estop sample (true, exact false, a sloppy false, unreadable bytes) and a scan (valid of any beam
count, nan / inf / negative / huge / zero ranges, all-nan, nan or zero angle_increment, the wrong beam count
for its angles, too many beams, delayed arrival, odd stamps). Inputs are missing for several steps at random.
Four setups: the shipped policy and a random MLP (a new action every cycle), estop_mode "odrive" and "zero",
inputs.use_header_stamps off and on, all with deploy/runtime.toml otherwise.

What must hold, checked after every call into the loop on what actually reached the bus (every frame the
fake ODrives received, decoded with runtime/drivers/odrive/cansimple.py) and on the loop's results/status:

* limits: every Set_Input_Vel is finite and within ``max_motor_rev_s``; each (left, right) pair, as body
  velocity, within the robot's ``max_linear_speed_m_s`` / ``max_angular_speed_rad_s``; the same for every
  cycle result and cmd_vel publication;
* smoothing: between consecutive wheel commands on the wire, v changes by at most ``a_lin * (dt + period +
  wait)`` and omega by ``a_ang * (dt + period + wait)``: dt = time between the two commands; one period of
  slack, as the smoother allows a full period's change on the first command after a rest; wait = the queue
  waits of the scans whose cycles ran in between, as the smoother steps over scan arrival times (so that a
  replay reproduces it), not over the times the commands go out. Exempt: a stop (both wheels zero) and, for
  v only, a linear stop (v = 0, the collision guard turning in place): stops go out at once
  (docs/reliability.md);
* estop: engaging sends the ODrive Estop frames ("odrive" mode) or zero ("zero" mode) from the estop call
  itself; while engaged no non-zero Set_Input_Vel is sent, and (odrive mode) the Estop frames are repeated
  at least every ``estop_repeat_s``;
* stale / missing input: the wheels are commanded non-zero only while a valid scan and a valid odometry
  sample are fresh: arrived at most the stale period ago (``stale_periods`` x control period, 0.3 s for the
  shipped policy; docs/wire-format.md "Staleness and stalls") and, with use_header_stamps, stamped within
  the stale period of the wall clock; one watchdog tick (20 ms) of slack. A valid goal must be set and the
  estop released;
* invalid input: a cycle on a scan with more than ``scan_max_invalid_fraction`` invalid beams, a stale
  scan, no odometry, no goal, a reached goal or an engaged estop commands a full stop, and the stop is on
  the wire when the call returns; rejected samples (and only those) are counted;
* the loop never raises, no cycle fails inside (``scan/cycle_error``), and every counter in status only
  grows.

Hypothesis runs derandomized (the same examples every run) with no example database, and without shrinking
(a failing sequence of loop calls shrinks for minutes; the failure names the step and what it broke):
LOOP_INVARIANT_EXAMPLES=N searches longer, LOOP_INVARIANT_SHRINK=1 shrinks a failure. The regressions the
property found are pinned by the plain tests at the end.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from helpers.hostile import ESTOP_FALSE, ESTOP_FALSE_TRAILING, ESTOP_TRUE
from helpers.loop_rig import Rig, goal_msg, make_rig, odom_msg
from helpers.onnx_policy import default_metadata, write_policy
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from hdlrm.runtime.config import RuntimeConfig, load_config
from hdlrm.runtime.control.safety import LINEAR_ONLY, StopReason
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.drivers.odrive.diff_drive import body_velocity
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.runtime.ros2 import messages as m

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHIPPED_POLICY = os.path.join(ROOT, "deploy", "policy.onnx")
SHIPPED_CONFIG = os.path.join(ROOT, "deploy", "runtime.toml")
TICK = 0.02  # s between watchdog ticks, as runtime/node.py's watchdog thread
WALL0 = 1.8e9  # the fake wall clock (s since the epoch) at fake clock 0
EPS = 1e-4  # float32 on the wire
EXAMPLES = int(os.environ.get("LOOP_INVARIANT_EXAMPLES", "25"))
PHASES = [Phase.explicit, Phase.generate] + ([Phase.shrink] if os.environ.get("LOOP_INVARIANT_SHRINK") else [])
PROPS = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None, phases=PHASES,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                        HealthCheck.function_scoped_fixture])


# --- generated inputs --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScanIn:
    kind: str  # clean | obstacle | specials | all_nan | inc_nan | inc_zero | wrong_count | too_many | empty
    beams: int
    special: float = math.nan
    share: float = 0.0  # of the beams set to ``special``
    obstacle_m: float = 1.0
    delay_s: float = 0.0  # arrival this long before the cycle runs (it waited in a queue)
    stamp: str = "now"  # header stamp: a key of STAMP_OFFSETS, or "repeat" (the previous scan's)
    encoded: bool = False


@dataclass(frozen=True)
class OdomIn:
    kind: str  # valid | jump | nan | inf | quaternion | frame | huge_twist
    dx: float = 0.0
    dy: float = 0.0
    yaw: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    arrival: str = "now"  # now | repeat | back | stale
    stamp: str = "now"  # header stamp: a key of STAMP_OFFSETS, or "repeat" (the previous odometry's)
    encoded: bool = False


@dataclass(frozen=True)
class GoalIn:
    kind: str  # near | at_robot | edge | nan | far | frame
    distance_m: float = 5.0  # of a near goal from the robot
    bearing: float = 0.0
    encoded: bool = False


@dataclass(frozen=True)
class Step:
    dt: float
    pause: bool  # the clock jumps by dt with no tick (the process was stopped)
    odom: OdomIn | None
    goal: GoalIn | None
    estop: str | None  # a key of ESTOP_PAYLOADS
    scan: ScanIn | None
    estop_last: bool  # the estop sample comes after the scan cycle instead of first


VALID_SCAN_KINDS = ("clean", "obstacle", "specials", "all_nan")
SPECIALS = [math.nan, math.inf, -math.inf, -1.0, 0.0, 1e30, 10.5, 0.05]

def weighted(common: Any, *rare: Any, weight: int = 10) -> st.SearchStrategy[Any]:
    """``common`` about ``weight`` times as often as each of ``rare``."""
    return st.sampled_from([common] * weight + list(rare))


def mostly(strategy: st.SearchStrategy[Any], missing: int = 1, present: int = 9) -> st.SearchStrategy[Any]:
    """``strategy``, or None (the input missing this step) about missing / (missing + present) of the time."""
    return st.one_of(*[strategy] * present, *[st.none()] * missing)


#: header stamps relative to the wall clock now (s); "zero": the epoch (a driver without a clock)
STAMP_OFFSETS = {"now": 0.0, "old": -0.2, "stale": -0.5, "future": 0.5, "zero": None}
STAMPS = weighted("now", "repeat", "old", "stale", "future", "zero", weight=8)
scans = st.builds(
    ScanIn,
    kind=weighted("clean", "obstacle", "obstacle", "specials", "specials", "all_nan", "inc_nan", "inc_zero",
                  "wrong_count", "too_many", "empty", weight=12),
    beams=st.sampled_from([180, 360, 720, 720, 1081, 7, 1]),
    special=st.sampled_from(SPECIALS),
    share=st.sampled_from([0.01, 0.1, 0.4, 0.6, 1.0]),
    obstacle_m=st.sampled_from([0.15, 0.3, 0.5, 1.0, 3.0]),
    delay_s=weighted(0.0, 0.05, 0.2, 0.4),
    stamp=STAMPS,
    encoded=st.booleans(),
)
odoms = st.builds(
    OdomIn,
    kind=weighted("valid", "jump", "nan", "inf", "quaternion", "frame", "huge_twist", weight=15),
    dx=st.floats(-0.1, 0.1), dy=st.floats(-0.1, 0.1), yaw=st.floats(-4.0, 4.0),
    v=st.floats(-0.3, 0.8), omega=st.floats(-1.5, 1.5),
    arrival=weighted("now", "repeat", "back", "stale", weight=15),
    stamp=STAMPS,  # repeating, going backwards, in the future (only read with inputs.use_header_stamps)
    encoded=st.booleans(),
)
goals = st.builds(
    GoalIn,
    kind=weighted("near", "at_robot", "edge", "nan", "far", "frame", weight=4),
    distance_m=st.floats(1.0, 40.0), bearing=st.floats(-math.pi, math.pi),
    encoded=st.booleans(),
)
ESTOPS = st.sampled_from([None] * 30 + ["engage", "engage_bytes", "release", "release", "release",
                                        "sloppy_release", "unreadable", "trailing"])


def steps(goal: st.SearchStrategy[GoalIn | None]) -> st.SearchStrategy[Step]:
    return st.builds(
        Step,
        dt=st.sampled_from([0.1] * 6 + [1 / 30] * 3 + [0.0, 0.01, 0.05, 0.15, 0.29, 0.31, 0.6]),
        pause=weighted(False, True, weight=20),
        odom=mostly(odoms),
        goal=goal,
        estop=ESTOPS,
        scan=mostly(scans),
        estop_last=st.booleans(),
    )


#: after a start with a goal 5 m ahead and good odometry; some sequences send a new goal every step
sequences = st.one_of(st.lists(steps(mostly(goals, missing=6, present=1)), min_size=10, max_size=40),
                      st.lists(steps(goals), min_size=10, max_size=25))


def scan_message(s: ScanIn, stamp: float = 0.0) -> tuple[m.LaserScan | bytes, bool, int]:
    """(message, layout valid by construction, invalid beams by REP 117) for ``s``, stamped ``stamp`` (s)."""
    n = {"too_many": 8193, "empty": 0}.get(s.kind, s.beams)
    inc = 2 * math.pi / max(s.beams, 1)
    angle_min = -math.pi
    angle_max = angle_min + inc * (s.beams - 1)
    if s.kind == "inc_nan":
        inc = math.nan
    elif s.kind == "inc_zero":
        inc = 0.0
    elif s.kind == "wrong_count":
        n = s.beams + 3  # the angles say s.beams: angle_max three increments off, and beyond a full turn
    ranges = np.full(n, 5.0, dtype=np.float32)
    ang = angle_min + (inc if math.isfinite(inc) else 0.0) * np.arange(n)
    if s.kind == "obstacle":
        ranges[np.abs((ang + math.pi) % (2 * math.pi) - math.pi) <= math.radians(20)] = s.obstacle_m
    elif s.kind == "specials":
        k = max(1, int(round(s.share * n)))
        ranges[np.linspace(0, n - 1, k).astype(int)] = np.float32(s.special)
    elif s.kind == "all_nan":
        ranges[:] = np.nan
    rmin, rmax = 0.1, 10.0
    msg = m.LaserScan(m.Header(m.Time.from_sec(stamp), "laser"), angle_min, angle_max, inc, 0.0, 1 / 30, rmin, rmax,
                      ranges, np.zeros(0, np.float32))
    valid = s.kind in VALID_SCAN_KINDS
    finite = np.isfinite(ranges)
    invalid = int(np.count_nonzero(np.isnan(ranges) | (finite & ((ranges < rmin) | (ranges > rmax)))))
    return (msg.encode() if s.encoded else msg), valid, invalid


def odom_message(o: OdomIn, x: float, y: float, stamp: float = 0.0
                 ) -> tuple[m.Odometry | bytes, bool, tuple[float, float]]:
    """(message, valid by construction, position it reports) for ``o`` around the robot at (x, y), stamped
    ``stamp`` (s since the epoch)."""
    px, py = x + o.dx, y + o.dy
    v, w = o.v, o.omega
    if o.kind == "jump":
        px += 3000.0 * math.copysign(1.0, o.dx or 1.0)
    elif o.kind == "huge_twist":
        v, w = 1e6, -1e4
    msg = odom_msg(px, py, o.yaw, v, w)
    msg.header.stamp = m.Time.from_sec(stamp)
    if o.kind == "nan":
        msg.pose.pose.position.y = math.nan
    elif o.kind == "inf":
        msg.twist.twist.linear.x = math.inf
    elif o.kind == "quaternion":
        msg.pose.pose.orientation = m.Quaternion(0.0, 0.0, 2.0, 2.0)
    elif o.kind == "frame":
        msg.header.frame_id = "map_wrong"
    valid = o.kind in ("valid", "jump", "huge_twist")
    return (msg.encode() if o.encoded else msg), valid, (px, py)


def goal_message(g: GoalIn, x: float, y: float) -> tuple[m.PoseStamped | bytes, bool, tuple[float, float]]:
    """(message, valid by construction: finite, odom frame, within 100 m of the robot, goal) for ``g``."""
    near = (x + g.distance_m * math.cos(g.bearing), y + g.distance_m * math.sin(g.bearing))
    gx, gy = {"near": near, "at_robot": (x, y), "edge": (x + 99.0, y), "nan": (math.nan, y),
              "far": (1e12, y), "frame": (x + 1.0, y)}[g.kind]
    msg = goal_msg(gx, gy)
    if g.kind == "frame":
        msg.header.frame_id = "elsewhere"
    valid = g.kind in ("near", "at_robot", "edge")
    return (msg.encode() if g.encoded else msg), valid, (gx, gy)


#: sloppy_release: a big-endian false (decodes, but is not the exact release payload: ignored, counted);
#: unreadable / trailing: do not decode (16 bytes past a false are not padding) and engage like a true
ESTOP_PAYLOADS: dict[str, Any] = {"engage": m.Bool(True), "engage_bytes": ESTOP_TRUE, "release": ESTOP_FALSE,
                                  "sloppy_release": b"\x00\x00\x00\x00\x00", "unreadable": b"\x07\x07",
                                  "trailing": ESTOP_FALSE_TRAILING}
ENGAGING = ("engage", "engage_bytes", "unreadable", "trailing")


# --- what the test knows about the inputs, independent of the loop ---------------------------------------------
@dataclass
class Inputs:
    """The inputs as delivered: when each valid scan and odometry sample may be driven on, the robot's pose
    from the last valid odometry, the goal, the estop as the samples set it."""

    #: clock intervals (from, to) in which a valid sample is fresh: from its arrival to the stale period after,
    #: and (inputs.use_header_stamps) while its header stamp is within the stale period of the wall clock
    scan_windows: list[tuple[float, float]] = field(default_factory=list)
    odom_windows: list[tuple[float, float]] = field(default_factory=list)
    odom_last_t: float | None = None
    scan_stamp: float | None = None
    odom_stamp: float | None = None
    pose: tuple[float, float] | None = None
    goal: tuple[float, float] | None = None
    goal_reached: bool = False
    estop: bool = False


def fresh(windows: list[tuple[float, float]], t: float, slack: float = 0.0) -> bool:
    """Some sample is fresh at ``t`` (``slack`` s later than its window allows)."""
    return any(lo - 1e-6 <= t <= hi + slack + 1e-6 for lo, hi in windows)


# --- the bus, as the ODrives see it ----------------------------------------------------------------------------
@dataclass
class WireCommand:
    t: float
    v: float
    omega: float

    @property
    def stop(self) -> bool:
        return self.v == 0.0 and self.omega == 0.0


class Violation(AssertionError):
    pass


@dataclass
class WireMonitor:
    """Decodes every frame the fake ODrives received and checks the per-frame and per-command invariants."""

    cfg: RuntimeConfig
    period_s: float
    left_id: int
    right_id: int
    setpoint: dict[int, float] = field(default_factory=dict)
    armed: dict[int, bool] = field(default_factory=dict)
    last: WireCommand | None = None
    commands: list[WireCommand] = field(default_factory=list)
    last_estop_frames_t: float | None = None
    estop_pairs: int = 0  # times both axes got an Estop frame in one call
    #: queue waits of the scans whose cycles ran since the last command (the smoother's slack, see _command)
    queued_s: float = 0.0
    read: int = 0

    def take(self, frames: list[Any], now: float, estop: bool) -> list[WireCommand]:
        """Check the frames received since the last call (sent at ``now``); the commands they made."""
        robot = self.cfg.robot
        out = []
        estop_nodes: set[int] = set()
        for msg in frames[self.read:]:
            node, cmd, payload = od.parse(msg)
            if cmd == od.Cmd.ESTOP:
                estop_nodes.add(node)
                self.armed[node] = False
            elif cmd == od.Cmd.SET_AXIS_STATE:
                self.armed[node] = payload == od.AxisState.CLOSED_LOOP_CONTROL
            elif cmd == od.Cmd.SET_INPUT_VEL:
                rev_s = payload.vel_rev_s
                if not (math.isfinite(rev_s) and abs(rev_s) <= robot.max_motor_rev_s * (1 + EPS)):
                    raise Violation(f"node {node}: Set_Input_Vel {rev_s} rev/s (limit {robot.max_motor_rev_s})")
                if estop and rev_s != 0.0:
                    raise Violation(f"node {node}: Set_Input_Vel {rev_s} rev/s while the estop is engaged")
                self.setpoint[node] = rev_s
                if node == self.right_id:  # the driver sends left then right, one pair per command
                    out.append(self._command(now))
        self.read = len(frames)
        if estop_nodes >= {self.left_id, self.right_id}:
            self.last_estop_frames_t = now
            self.estop_pairs += 1
        return out

    def _command(self, now: float) -> WireCommand:
        robot = self.cfg.robot
        v, w = body_velocity(self.setpoint.get(self.left_id, 0.0), self.setpoint.get(self.right_id, 0.0), robot)
        v, w = (0.0 if abs(v) < 1e-9 else v), (0.0 if abs(w) < 1e-9 else w)
        if abs(v) > robot.max_linear_speed_m_s * (1 + EPS) or abs(w) > robot.max_angular_speed_rad_s * (1 + EPS):
            raise Violation(f"wheel command v={v:.4f} m/s, omega={w:.4f} rad/s beyond the robot's limits")
        cmd = WireCommand(now, v, w)
        prev = self.last
        if prev is not None and not cmd.stop:
            lin, ang = self.cfg.smoother.limits(robot)
            # the smoother steps over the cycles' scan *arrival* times (so a replay reproduces it), so each scan
            # that waited in a queue allows its wait on top of the time between the two commands
            span = max(now - prev.t, 0.0) + self.period_s + self.queued_s
            if cmd.v != 0.0 and abs(cmd.v - prev.v) > lin * span + EPS:
                raise Violation(f"v jumped {prev.v:.4f} -> {cmd.v:.4f} m/s in {now - prev.t:.3f} s "
                                f"(smoother limit {lin} m/s^2)")
            if abs(cmd.omega - prev.omega) > ang * span + EPS:
                raise Violation(f"omega jumped {prev.omega:.4f} -> {cmd.omega:.4f} rad/s in {now - prev.t:.3f} s "
                                f"(smoother limit {ang} rad/s^2)")
        self.last = cmd
        self.commands.append(cmd)
        self.queued_s = 0.0
        return cmd

    def driving(self) -> bool:
        """The axes are in closed loop with a non-zero setpoint on either."""
        ids = (self.left_id, self.right_id)
        return all(self.armed.get(n, False) for n in ids) and any(self.setpoint.get(n, 0.0) != 0.0 for n in ids)


# --- counters in status ------------------------------------------------------------------------------------------
COUNTER_PATHS = [
    ("scans",), ("stalls",), ("invalid_beams_total",), ("shield_overrides",),
    ("latency", "cycles"), ("latency", "deadline_misses"), ("estop_unreadable", "count"),
    ("shield", "decisions"), ("shield", "overrides"), ("shield", "fallbacks"),
    ("smoother", "limited_cycles"), ("smoother", "bypassed_stops"),
    *[("can", k) for k in ("bus_errors", "reopens", "frames_sent", "frames_received", "foreign_frames",
                           "commands_deferred", "nonfinite_commands", "stale_targets_zeroed",
                           "rearm_commands_withheld")],
    ("can", "nodes", "left", "malformed_frames"), ("can", "nodes", "right", "malformed_frames"),
]
COUNTER_MAPS = ["rejected", "rejected_by_kind", "safety_stops"]


def counters(status: dict[str, Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for path in COUNTER_PATHS:
        v: Any = status
        for k in path:
            v = v[k]
        out["/".join(path)] = v
    for key in COUNTER_MAPS:
        for k, n in status[key].items():
            out[f"{key}/{k}"] = n
    return out


# --- the driver --------------------------------------------------------------------------------------------------
class Run:
    """One generated sequence against one fresh loop, checking every invariant after every call."""

    def __init__(self, rig: Rig):
        self.rig = rig
        self.loop = rig.loop
        self.cfg = rig.loop.cfg
        self.stale_s = rig.loop.stale_s
        self.inputs = Inputs()
        robot = self.cfg.robot
        self.wire = WireMonitor(self.cfg, rig.loop.period_s, robot.left.node_id, robot.right.node_id)
        self.counters: dict[str, int] = {}
        self.cycles: list[Any] = []
        #: the clock jumped with no call into the loop (a pause): until a tick or a scan cycle has run, the
        #: deadlines are not checked (an estop sample or a dropped scan is handled first, which is not where
        #: stale inputs or a stall are noticed; the watchdog thread ticks within 20 ms)
        self.paused = False
        self._observe(sending=False)

    @property
    def now(self) -> float:
        return self.rig.clock.t

    # the calls, each followed by the checks
    def _observe(self, sending: bool, engaged_now: bool = False) -> list[WireCommand]:
        self.rig.nodes.process()
        before = self.wire.estop_pairs
        made = self.wire.take(self.rig.nodes.frames, self.now, self.inputs.estop)
        st_ = self.loop.status()
        assert st_["estop"] == self.inputs.estop
        if engaged_now:  # the estop call itself put the stop on the bus
            if self.loop.estop_by_odrive:
                assert self.wire.estop_pairs > before, "no Estop frames from the estop call"
            else:
                assert made and made[-1].stop, "no zero Set_Input_Vel from the estop call"
        assert not self.wire.driving() or not self.inputs.estop, "driving while the estop is engaged"
        if sending and not self.paused:
            self._check_deadlines()
        c = counters(st_)
        for k, old in self.counters.items():
            assert c.get(k, 0) >= old, f"status counter {k} went down: {old} -> {c.get(k, 0)}"
        self.counters = c
        assert "scan/cycle_error" not in c, st_["last_rejection"]
        for v, w, _ in self.rig.cmd_vel:
            self._in_limits(v, w, "cmd_vel")
        self.rig.cmd_vel.clear()
        return made

    def _check_deadlines(self) -> None:
        """The wheels turn only on fresh, valid inputs (one watchdog tick of slack, after any sending call)."""
        if not self.wire.driving():
            return
        i, now = self.inputs, self.now
        assert i.goal is not None, "driving without a valid goal"
        assert fresh(i.scan_windows, now, TICK), (
            f"driving at {now:.3f} with no fresh valid scan (stale period {self.stale_s} s): {i.scan_windows[-3:]}")
        assert fresh(i.odom_windows, now, TICK), (
            f"driving at {now:.3f} with no fresh valid odometry (stale period {self.stale_s} s): "
            f"{i.odom_windows[-3:]}")

    def _stamp(self, kind: str, previous: float | None) -> float:
        wall = WALL0 + self.now
        if kind == "repeat":
            return wall if previous is None else previous
        offset = STAMP_OFFSETS[kind]
        return 0.0 if offset is None else wall + offset

    def _window(self, windows: list[tuple[float, float]], arrival: float, stamp: float) -> None:
        lo, hi = arrival, arrival + self.stale_s
        if self.cfg.inputs.use_header_stamps:
            lo, hi = max(lo, stamp - WALL0 - self.stale_s), min(hi, stamp - WALL0 + self.stale_s)
        if lo <= hi:
            windows.append((lo, hi))
        windows[:] = [w for w in windows if w[1] >= self.now - 1.0]  # only recent ones can matter

    def _in_limits(self, v: float, w: float, what: str) -> None:
        r = self.cfg.robot
        assert math.isfinite(v) and math.isfinite(w), f"{what}: non-finite ({v}, {w})"
        assert abs(v) <= r.max_linear_speed_m_s + 1e-9 and abs(w) <= r.max_angular_speed_rad_s + 1e-9, (
            f"{what}: ({v}, {w}) beyond the robot's limits")

    def _rejected(self) -> int:
        return sum(self.loop.rejected.values())

    def advance(self, dt: float, pause: bool) -> None:
        if pause:
            self.rig.clock.t += dt
            self.paused = True
            return
        end = self.now + dt
        while self.now < end - 1e-12:
            self.rig.clock.t = min(self.now + TICK, end)
            self.loop.tick()
            self.paused = False
            self._observe(sending=True)
            if self.inputs.estop and self.loop.estop_by_odrive:
                assert self.wire.last_estop_frames_t is not None
                assert self.now - self.wire.last_estop_frames_t <= self.cfg.safety.estop_repeat_s + 1e-9, (
                    "Estop frames not repeated")

    def odom(self, o: OdomIn) -> None:
        x, y = self.inputs.pose or (0.0, 0.0)
        stamp = self._stamp(o.stamp, self.inputs.odom_stamp)
        self.inputs.odom_stamp = stamp
        msg, valid, pose = odom_message(o, x, y, stamp)
        t = {"now": self.now, "repeat": self.inputs.odom_last_t if self.inputs.odom_last_t is not None else self.now,
             "back": self.now - 0.1, "stale": self.now - 2 * self.stale_s}[o.arrival]
        before = self._rejected()
        assert self.loop.on_odom(msg, t) is valid
        assert self._rejected() == before + (not valid)
        if valid:
            i = self.inputs
            self._window(i.odom_windows, t, stamp)
            i.odom_last_t, i.pose = t, pose
        self._observe(sending=False)

    def goal(self, g: GoalIn) -> None:
        x, y = self.inputs.pose or (0.0, 0.0)
        msg, valid, target = goal_message(g, x, y)
        before = self._rejected()
        assert self.loop.on_goal(msg) is valid
        assert self._rejected() == before + (not valid)
        if valid and target != self.inputs.goal:
            self.inputs.goal, self.inputs.goal_reached = target, False
        self._observe(sending=False)

    def estop(self, kind: str) -> None:
        was = self.inputs.estop
        before = self._rejected()
        self.loop.on_estop(ESTOP_PAYLOADS[kind])
        assert self._rejected() == before + (kind == "sloppy_release")
        if kind in ENGAGING:
            self.inputs.estop = True
        elif kind == "release":
            self.inputs.estop = False
        self._observe(sending=True, engaged_now=self.inputs.estop and not was)

    def scan(self, s: ScanIn) -> None:
        stamp = self._stamp(s.stamp, self.inputs.scan_stamp)
        self.inputs.scan_stamp = stamp
        msg, valid, invalid = scan_message(s, stamp)
        t = self.now - s.delay_s
        before = self._rejected()
        self.wire.queued_s += s.delay_s if valid else 0.0  # a dropped scan decides nothing
        res = self.loop.on_scan(msg, t)
        i = self.inputs
        if not valid:  # dropped, not acted on: stale inputs are the watchdog tick's to stop (docs/wire-format.md)
            assert res.reasons == [StopReason.BAD_SCAN] and self._rejected() == before + 1
            self._observe(sending=True)
            return
        self.paused = False  # a cycle ran: it notices a stall itself
        assert StopReason.BAD_SCAN not in res.reasons and self._rejected() == before
        self.cycles.append(res)
        self._in_limits(res.v, res.omega, "cycle result")
        self._window(i.scan_windows, t, stamp)
        if i.goal is not None and i.pose is not None and not i.goal_reached:
            i.goal_reached = math.dist(i.goal, i.pose) <= self.cfg.control.goal_tolerance_m
        must_stop = {
            "estop": i.estop,
            "invalid scan": invalid > self.cfg.inputs.scan_max_invalid_fraction * len(np.asarray(
                msg.ranges if isinstance(msg, m.LaserScan) else m.LaserScan.decode(msg).ranges)),
            "stale scan": s.delay_s > self.stale_s or (
                self.cfg.inputs.use_header_stamps and abs(WALL0 + self.now - stamp) > self.stale_s + 1e-6),
            "no odometry": not fresh(i.odom_windows, self.now),  # when the command goes out
            "no goal": i.goal is None,
            "goal reached": i.goal_reached,
        }
        why = [k for k, v in must_stop.items() if v]
        if why:
            assert (res.v, res.omega) == (0.0, 0.0), f"cycle commanded ({res.v}, {res.omega}) despite {why}"
        self._observe(sending=True)
        if any(r not in LINEAR_ONLY for r in res.reasons):  # a full stop goes out at once
            assert not self.wire.driving(), f"stop {res.reasons} not on the bus when the cycle returned"

    def step(self, s: Step) -> None:
        self.advance(s.dt, s.pause)
        if s.pause and s.scan is None:
            self.loop.tick()  # the watchdog thread wakes first
            self.paused = False
            self._observe(sending=True)
        if s.estop is not None and not s.estop_last:
            self.estop(s.estop)
        if s.odom is not None:
            self.odom(s.odom)
        if s.goal is not None:
            self.goal(s.goal)
        if s.scan is not None:
            self.scan(s.scan)
        if s.estop is not None and s.estop_last:
            self.estop(s.estop)


def start_run(rig: Rig) -> Run:
    run = Run(rig)
    run.odom(OdomIn("valid"))
    run.goal(GoalIn("near"))
    return run


# --- the rigs ----------------------------------------------------------------------------------------------------
def shipped_config(estop_mode: str, header_stamps: bool = False) -> RuntimeConfig:
    cfg = load_config(SHIPPED_CONFIG)
    cfg.safety.estop_mode = estop_mode
    cfg.inputs.use_header_stamps = header_stamps
    return cfg


@pytest.fixture(scope="module")
def policies(tmp_path_factory: Any) -> dict[str, OnnxPolicy]:
    """The shipped policy, and a random MLP over the test action table (changes its mind every cycle)."""
    meta = default_metadata()
    path = write_policy(tmp_path_factory.mktemp("loop-inv") / "mlp.onnx", meta, "mlp", seed=3)
    return {"shipped": OnnxPolicy(SHIPPED_POLICY), "mlp": OnnxPolicy(path)}


def fresh_rig(policy: OnnxPolicy, estop_mode: str, header_stamps: bool = False) -> Rig:
    cfg = shipped_config(estop_mode, header_stamps)
    rig = make_rig(None, cfg, policy=policy, smoother=None)  # the smoother as shipped
    rig.loop.perf_clock = rig.clock  # no real-time latency in fake time: deadline misses would be load noise
    clock = rig.clock
    rig.loop.wall_clock = lambda: WALL0 + clock.t
    rig.motors.feed_tick_s = TICK
    return rig


#: (policy, estop_mode, inputs.use_header_stamps): each pair of choices once
SETUPS = [("shipped", "odrive", False), ("shipped", "zero", True), ("mlp", "odrive", True), ("mlp", "zero", False)]


@pytest.mark.parametrize(("policy_name", "estop_mode", "header_stamps"), SETUPS)
@PROPS
@given(seq=sequences)
def test_loop_invariants_hold_under_generated_inputs(policies: dict[str, OnnxPolicy], policy_name: str,
                                                     estop_mode: str, header_stamps: bool, seq: list[Step]) -> None:
    rig = fresh_rig(policies[policy_name], estop_mode, header_stamps)
    try:
        run = start_run(rig)
        for k, s in enumerate(seq):
            try:
                run.step(s)
            except AssertionError as e:
                raise AssertionError(f"step {k} of {len(seq)} ({s}): {e}") from e
    finally:
        rig.close()


# --- the checks can fail -----------------------------------------------------------------------------------------
def _pair(monitor: WireMonitor, left: float, right: float, t: float, estop: bool = False) -> list[WireCommand]:
    frames = [od.encode_set_input_vel(monitor.left_id, left), od.encode_set_input_vel(monitor.right_id, right)]
    monitor.read = 0
    return monitor.take(frames, t, estop)


def test_the_wire_monitor_refuses_jumps_excess_speed_and_motion_under_estop() -> None:
    cfg = RuntimeConfig()
    monitor = WireMonitor(cfg, 0.1, cfg.robot.left.node_id, cfg.robot.right.node_id)
    rev_s = 0.1 / (2 * math.pi * cfg.robot.wheel_radius_m) * cfg.robot.gear_ratio  # 0.1 m/s
    assert _pair(monitor, 0.0, 0.0, 0.0)[0].stop
    assert _pair(monitor, rev_s, -rev_s, 0.1)[0].v == pytest.approx(0.1, rel=1e-5)  # one period's ramp
    with pytest.raises(Violation, match="v jumped"):
        _pair(monitor, 6 * rev_s, -6 * rev_s, 0.11)  # 0.1 -> 0.6 m/s in 10 ms
    assert _pair(monitor, 0.0, 0.0, 0.12)[0].stop  # a stop goes out at once
    with pytest.raises(Violation, match="limit"):
        _pair(monitor, 1.5 * cfg.robot.max_motor_rev_s, 0.0, 0.2)
    with pytest.raises(Violation, match="estop"):
        _pair(monitor, rev_s, -rev_s, 0.3, estop=True)


def test_the_run_catches_a_loop_without_its_smoother(policies: dict[str, OnnxPolicy]) -> None:
    rig = fresh_rig(policies["shipped"], "odrive")
    try:
        rig.loop.smoother.enabled = False  # the policy's 0.6-0.8 m/s from rest in one cycle
        run = start_run(rig)
        with pytest.raises(Violation, match="jumped"):
            run.step(Step(0.1, False, OdomIn("valid"), None, None, ScanIn("clean", 720), False))
    finally:
        rig.close()


def test_a_healthy_run_drives_and_missing_inputs_stop_it(policies: dict[str, OnnxPolicy]) -> None:
    # the property is not vacuous: on good inputs the wheels turn, ramped; every input missing stops them
    rig = fresh_rig(policies["shipped"], "odrive")
    try:
        run = start_run(rig)
        for _ in range(10):
            run.step(Step(0.1, False, OdomIn("valid"), None, None, ScanIn("clean", 720), False))
        moving = [c for c in run.wire.commands if not c.stop]
        assert len(moving) >= 8 and max(c.v for c in moving) >= 0.5
        assert rig.loop.status()["smoother"]["limited_cycles"] >= 4  # it ramped up from rest
        run.step(Step(0.6, False, None, None, None, None, False))  # nothing for 0.6 s
        assert run.wire.last is not None and run.wire.last.stop and not run.wire.driving()
    finally:
        rig.close()


# --- regressions found by the property -------------------------------------------------------------------------
def test_odometry_going_silent_between_scans_stops_at_the_next_tick(policies: dict[str, OnnxPolicy]) -> None:
    # before: only a scan cycle judged the odometry, so with the scans stopping shortly after it the wheels kept
    # the last command until the *scan* went stale: up to twice the stale period on odometry older than it
    rig = fresh_rig(policies["shipped"], "odrive")
    try:
        run = start_run(rig)
        for _ in range(5):
            run.step(Step(0.1, False, OdomIn("valid"), None, None, ScanIn("clean", 720), False))
        run.step(Step(0.25, False, None, None, None, ScanIn("clean", 720), False))  # odometry 0.25 s old
        assert run.wire.driving()
        run.step(Step(0.08, False, None, None, None, None, False))  # odometry 0.33 s old, the scan 0.08 s
        assert not run.wire.driving()
        assert rig.loop.status()["stop_reasons"] == [StopReason.STALE_ODOM]
    finally:
        rig.close()


def test_a_scan_that_waited_does_not_make_old_odometry_fresh(policies: dict[str, OnnxPolicy]) -> None:
    # before: the cycle judged the odometry against the scan's arrival, so a scan that had waited 0.25 s in a
    # queue let odometry 0.45 s old (at the send) drive the wheels
    rig = fresh_rig(policies["shipped"], "odrive")
    try:
        run = start_run(rig)
        for _ in range(5):
            run.step(Step(0.1, False, OdomIn("valid"), None, None, ScanIn("clean", 720), False))
        run.step(Step(0.45, False, None, None, None, None, False))  # stopped: nothing fresh
        assert not run.wire.driving()
        res = rig.loop.on_scan(scan_message(ScanIn("clean", 720))[0], rig.clock.t - 0.25)
        assert (res.v, res.omega) == (0.0, 0.0) and StopReason.STALE_ODOM in res.reasons
    finally:
        rig.close()


def test_a_scan_whose_header_stamp_goes_stale_stops_at_the_next_tick(policies: dict[str, OnnxPolicy]) -> None:
    # before (inputs.use_header_stamps): the cycle judged the scan's stamp, the tick only its arrival, so a scan
    # stamped 0.2 s before it arrived kept the wheels going 0.2 s after its stamp was older than the stale period
    rig = fresh_rig(policies["shipped"], "odrive", header_stamps=True)
    try:
        run = start_run(rig)
        for _ in range(5):
            run.step(Step(0.1, False, OdomIn("valid"), None, None, ScanIn("clean", 720), False))
        run.step(Step(0.1, False, OdomIn("valid"), None, None, ScanIn("clean", 720, stamp="old"), False))
        assert run.wire.driving()
        run.step(Step(0.12, False, OdomIn("valid"), None, None, None, False))  # its stamp is 0.32 s old
        assert not run.wire.driving()
        assert rig.loop.status()["stop_reasons"] == [StopReason.STALE_SCAN]
    finally:
        rig.close()
