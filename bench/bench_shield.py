"""Time one safety-shield cycle (hdlrm.runtime.control.shield) on scans from the fast simulator's worlds.

    python bench/bench_shield.py [--cycles 2000] [--env-type dynamic] [--velocity-noise 0.01]
                                 [--repeats K] [--passes P] [--refine R] [--baseline OLD_SHIELD.py]
                                 [--set KEY=VALUE ...] [--baseline-set KEY=VALUE ...]

Two sources of cycles (``--source``):

* ``straight`` (default, the stress set): scans cast with the simulator's exact LiDAR (720 beams) at the
  scenario start and along a straight 0.4 m/s drive that ignores what is in the way, so the moving-obstacle
  tracker sees real frame-to-frame pedestrian motion, and many cycles drive into walls (fallbacks) or are
  cast from inside an obstacle (the in-footprint path), more than a robot meets;
* ``episodes``: the cycles a robot meets. ``--policy`` (default deploy/policy.onnx) drives episodes of the
  fast simulator behind the shield (the runtime's one-robot path, ``hdlrm-eval --n-envs 1 --guidance map
  --shield on``, from scenario ``--seed``), and every call of ``SafetyShield.select`` is recorded: its scan,
  measured velocity, pose, time and the policy's Q-values. The bench then times those calls with the
  evaluation's shield parameters (the simulated robot's radius and limits). ``--humans`` sets the crowd
  size. Episodes run until ``--cycles`` calls are recorded.

Reports the median, p99 and max of SafetyShield.select over the cycles, with the shipped policy's 22-entry
action table.

With ``straight``, the measured velocity is (0.4 m/s, 0) in every cycle unless ``--velocity-noise`` adds a
different offset (uniform, +- that many m/s and rad/s) each cycle (with ``episodes``, to the recorded one):
the shield reuses its rollouts while the measured velocity repeats (a robot at rest; the simulators holding
an action at its target speed), which odometry on a robot rarely does, so the noisy setting is the runtime's
case.

``--repeats K`` (K > 1) separates a cycle's own cost from the machine's scheduling noise: every cycle is run K
times from the same shield state (the shield's attributes are saved before the cycle and put back before each
repeat, so the tracker state evolves exactly as with one call, and the reused-rollout tag is put back too, so
no repeat reuses the rollouts of the one before unless one call would), and the bench reports the percentiles
of the per-cycle minimum of the wall time (perf_counter_ns) and of the thread's CPU time (thread_time_ns,
which leaves out the time the thread waited for a core), then a breakdown by what the cycle did: fallback
taken or not, moving discs, candidate segments of the tracker, escape active (the robot inside the margin of
a static point in a cycle with admissible actions). The first line stays the single-call measurement (the
first repeat of each cycle). Every repeat's decision is checked against one call per cycle on a second
shield. ``--passes P`` runs the whole sequence P times (fresh shields, the same states) and takes the minimum
over all P x K runs of a cycle: on a machine shared with other jobs the repeats of one cycle follow each other
within a millisecond, so a co-running job slows them alike; passes seconds apart see other phases of it.
``--refine R`` adds one more pass in which the slowest 5 % of cycles (by any version's minimum so far) run R
times, so that the tail's minimum is the cycle's own cost and not a co-running job's.

``--baseline FILE`` loads another version of runtime/control/shield.py (e.g. ``git show
070701a:runtime/control/shield.py > /tmp/shield_before.py``) and times it interleaved with the current one,
cycle by cycle and repeat by repeat, on the same scans (the load hits both alike). ``--set`` and
``--baseline-set`` give either version ShieldParams values (``--baseline-set`` alone: the current code with
them as the baseline, e.g. ``--baseline-set static_rule=hold``); each version's decisions must equal its own
one-call-per-cycle run.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hdlrm.runtime.control.shield import SafetyShield, ShieldParams
from hdlrm.sim_bridge.fast.pedestrians import PedestrianModel
from hdlrm.sim_bridge.fast.vec_env import cast_lidar
from hdlrm.sim_bridge.worlds import make_scenario

ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]


REPO = Path(__file__).resolve().parents[1]


class Cycle(NamedTuple):
    """One shield call's inputs; ``new``: the shield's tracks are reset before it (a new episode)."""

    ranges: np.ndarray
    angle_min: float
    inc: float
    v0: float
    w0: float
    pose: tuple[float, float, float]
    t: float
    q: np.ndarray
    new: bool


def scans(env_type: str, n: int, velocity_noise: float = 0.0) -> list[Cycle]:
    """The stress set: a straight drive from each scenario's start, 50 cycles a scenario."""
    rng = np.random.default_rng(0)
    noise = rng.uniform(-velocity_noise, velocity_noise, (n, 2))
    q = np.linspace(0, 1, len(ACTIONS))
    inc = 2 * np.pi / 720
    out: list[Cycle] = []
    seed = 1_000_000
    while len(out) < n:
        sc = make_scenario(env_type, seed)
        peds = PedestrianModel(sc)
        x, y, yaw = sc.start
        for k in range(50):
            if len(out) == n:
                break
            r = cast_lidar(sc, (x, y, yaw), sc.peds.positions, sc.peds.radius)
            i = len(out)
            out.append(Cycle(np.asarray(r, dtype=np.float32), -np.pi, inc, 0.4 + float(noise[i, 0]),
                             float(noise[i, 1]), (x, y, yaw), 0.1 * k, q, k == 0))
            peds.step(0.1, (x, y))
            x, y = x + 0.04 * np.cos(yaw), y + 0.04 * np.sin(yaw)
        seed += 1
    return out


def episode_cycles(env_type: str, n: int, policy_path: str, seed: int, humans: int | None,
                   velocity_noise: float = 0.0) -> tuple[list[Cycle], dict[str, Any], list[tuple[float, float]], str]:
    """The shield calls of fast-simulator episodes of ``policy_path`` behind the shield (one robot, map
    guidance), until ``n`` are recorded: (cycles, the evaluation's ShieldParams overrides, the action table,
    a summary line). ``velocity_noise`` adds a uniform offset to each recorded measured velocity."""
    from hdlrm.sim_bridge.evaluation.cli import make_eval_policy, run_fast, shield_params, world_overrides
    from hdlrm.sim_bridge.worlds import default_config

    policy = make_eval_policy(policy_path, env_type, shield=True)
    cycles: list[Cycle] = []
    new = [True]
    select, reset = SafetyShield.select, SafetyShield.reset

    def recording_select(self: SafetyShield, q: np.ndarray, ranges: np.ndarray, angle_min: float, inc: float,
                         v0: float, w0: float, pose: tuple[float, float, float], t: float) -> Any:
        cycles.append(Cycle(np.array(ranges, copy=True), float(angle_min), float(inc), float(v0), float(w0),
                            (float(pose[0]), float(pose[1]), float(pose[2])), float(t), np.array(q, copy=True),
                            new[0]))
        new[0] = False
        return select(self, q, ranges, angle_min, inc, v0, w0, pose, t)

    def recording_reset(self: SafetyShield) -> None:
        new[0] = True
        reset(self)

    episodes, next_seed = 0, seed
    SafetyShield.select, SafetyShield.reset = recording_select, recording_reset  # type: ignore[method-assign]
    try:
        while len(cycles) < n:
            k = max(1, min(50, (n - len(cycles)) // 150 + 1))  # ~150 cycles an episode: a few at a time
            records, _ = run_fast(policy, env_type, k, next_seed, n_envs=1, guidance="map",
                                 world_config=world_overrides(env_type, humans))
            episodes += len(records)
            next_seed += k
    finally:
        SafetyShield.select, SafetyShield.reset = select, reset  # type: ignore[method-assign]
    cycles = cycles[:n]
    rng = np.random.default_rng(0)
    if velocity_noise:
        noise = rng.uniform(-velocity_noise, velocity_noise, (len(cycles), 2))
        cycles = [c._replace(v0=c.v0 + float(dv), w0=c.w0 + float(dw)) for c, (dv, dw) in zip(cycles, noise.tolist(),
                                                                                              strict=True)]
    p = shield_params(default_config(env_type).robot)
    over = {"robot_radius_m": p.robot_radius_m, "accel_max_mps2": p.accel_max_mps2,
            "alpha_max_radps2": p.alpha_max_radps2}
    actions = [tuple(map(float, a)) for a in policy.meta.actions]
    info = (f"{episodes} episodes of {Path(policy_path).name} behind the shield from seed {seed}"
            + (f", {humans} people" if humans is not None else ""))
    return cycles, over, actions, info


def load_shield_class(path: str) -> Any:
    """SafetyShield of another version of runtime/control/shield.py (its imports resolve in this tree)."""
    spec = importlib.util.spec_from_file_location("shield_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"bench_shield: cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["shield_baseline"] = mod
    spec.loader.exec_module(mod)
    return mod.SafetyShield, mod.ShieldParams


def overrides(items: list[str], params_cls: Any) -> dict[str, Any]:
    """KEY=VALUE strings as ShieldParams keyword arguments, each parsed as its field's default's type."""
    defaults = {f.name: f.default for f in dataclasses.fields(params_cls)}
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in defaults:
            raise SystemExit(f"bench_shield: no shield parameter {key!r}")
        kind = type(defaults[key])
        out[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return out


def decision_key(d: Any) -> tuple[int, bool, bool, int, int]:
    return (d.action, d.overridden, d.fallback, d.n_admissible, d.n_moving)


class Timed:
    """One shield version under the bench: per cycle the single-call time, the minimum wall and CPU time over
    all runs of it, and what the cycle did."""

    def __init__(self, cls: Any, params_cls: Any, n: int, overrides: dict[str, Any] | None = None,
                 actions: list[tuple[float, float]] | None = None):
        table = actions or ACTIONS
        self.make = lambda: cls(table, params_cls(**(overrides or {})))
        self.sh = self.make()
        self.first = np.zeros(n)  # us: the first run of each cycle (one call, as without --repeats)
        self.wall = np.full(n, np.inf)  # us: the minimum over all runs
        self.cpu = np.full(n, np.inf)
        self.runs = np.zeros(n, np.int64)
        self.decisions: list[tuple[int, bool, bool, int, int]] = []
        self.fallback = np.zeros(n, bool)
        self.n_moving = np.zeros(n, np.int64)
        self.n_segments = np.zeros(n, np.int64)
        self.escape = np.zeros(n, bool)
        self._saved: dict[str, Any] = {}

    def save(self) -> None:
        self._saved = dict(self.sh.__dict__)

    def run(self, i: int, again: bool, c: Cycle) -> None:
        """Cycle i; ``again``: from the state saved before its first run in this pass (the buffers' contents
        are tagged by _rollout_vw / _traj_vw, which the saved state puts back)."""
        sh = self.sh
        if again:
            sh.__dict__.update(self._saved)
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        d = sh.select(c.q, c.ranges, c.angle_min, c.inc, c.v0, c.w0, c.pose, c.t)
        t1 = time.perf_counter_ns()
        c1 = time.thread_time_ns()
        wall, cpu = (t1 - t0) * 1e-3, (c1 - c0) * 1e-3
        self.wall[i] = min(self.wall[i], wall)
        self.cpu[i] = min(self.cpu[i], cpu)
        key = decision_key(d)
        if not self.runs[i]:
            self.first[i] = wall
            self.decisions.append(key)
            p = sh.p
            self.fallback[i] = d.fallback
            self.n_moving[i] = d.n_moving
            self.n_segments[i] = len(sh._prev_c)
            self.escape[i] = (not d.fallback and p.escape and sh._last_near is not None
                              and sh._rf_min - p.robot_radius_m < p.margin_m)
        elif key != self.decisions[i]:
            raise SystemExit(f"bench_shield: cycle {i} run {self.runs[i]} decided {key}, the first "
                             f"{self.decisions[i]}")
        self.runs[i] += 1


def pct(x: np.ndarray) -> str:
    return f"median {np.median(x):6.1f}  p99 {np.percentile(x, 99):6.1f}  max {x.max():6.1f}"


def bucket(n: int, edges: tuple[int, ...]) -> str:
    for lo, hi in zip(edges, edges[1:], strict=False):
        if n < hi:
            return str(lo) if hi == lo + 1 else f"{lo}-{hi - 1}"
    return f">={edges[-1]}"


def breakdown(tm: Timed, best: np.ndarray) -> None:
    """Per category of cycle: count, median and p99 of the per-cycle minimum, and its share of the slowest 1 %."""
    slow = best >= np.percentile(best, 99)
    cats = {
        "fallback": np.where(tm.fallback, "yes", "no"),
        "moving discs": np.array([bucket(int(k), (0, 1, 2, 3, 5)) for k in tm.n_moving]),
        "candidate segments": np.array([bucket(int(k), (0, 3, 6, 10, 15)) for k in tm.n_segments]),
        "escape active": np.where(tm.escape, "yes", "no"),
    }
    for name, lab in cats.items():
        for v in sorted(set(lab.tolist()), key=lambda s: int(s.lstrip(">=").split("-")[0]) if s[-1].isdigit() else s):
            sel = lab == v
            x = best[sel]
            print(f"  {name:19s} {v:>6s}: {sel.sum():5d} cycles, min-of-K median {np.median(x):6.1f} us, "
                  f"p99 {np.percentile(x, 99):6.1f} us; {int((sel & slow).sum()):3d} of the {int(slow.sum())} "
                  f"slowest 1 %")
    combos: dict[tuple[str, ...], int] = {}
    for i in np.flatnonzero(slow):
        key = tuple(f"{name} {lab[i]}" for name, lab in cats.items())
        combos[key] = combos.get(key, 0) + 1
    for key, count in sorted(combos.items(), key=lambda kv: -kv[1]):
        print(f"  slowest 1 %: {count:3d} x {', '.join(key)}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--env-type", default="dynamic")
    ap.add_argument("--source", choices=["straight", "episodes"], default="straight",
                    help="straight: the stress set of straight drives; episodes: a policy's cycles behind the shield")
    ap.add_argument("--policy", default=str(REPO / "deploy" / "policy.onnx"), help="--source episodes: the policy")
    ap.add_argument("--seed", type=int, default=60000, help="--source episodes: the first scenario (hdlrm-eval --seed)")
    ap.add_argument("--humans", type=int, default=None, help="--source episodes: crowd size (hdlrm-eval --humans)")
    ap.add_argument("--velocity-noise", type=float, default=0.0,
                    help="a new measured-velocity offset each cycle, uniform +- this (m/s, rad/s)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="run each cycle this many times from the same state; report the per-cycle minimum")
    ap.add_argument("--passes", type=int, default=1,
                    help="run the whole sequence this many times; the minimum is over passes x repeats")
    ap.add_argument("--refine", type=int, default=0,
                    help="one more pass in which the slowest 5 %% of cycles run this many times")
    ap.add_argument("--baseline", default=None,
                    help="another version of runtime/control/shield.py, timed interleaved with this one")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a ShieldParams value for this version (repeatable), e.g. static_rule=hold")
    ap.add_argument("--baseline-set", action="append", default=[], metavar="KEY=VALUE",
                    help="the same for the baseline; without --baseline the baseline is this version with them")
    a = ap.parse_args()
    if a.repeats < 1 or a.passes < 1 or a.refine < 0:
        raise SystemExit("bench_shield: --repeats and --passes must be >= 1, --refine >= 0")
    if a.cycles < 1:
        raise SystemExit("bench_shield: --cycles must be >= 1")
    over: dict[str, Any] = {}
    actions = ACTIONS
    if a.source == "episodes":
        data, over, actions, info = episode_cycles(a.env_type, a.cycles, a.policy, a.seed, a.humans, a.velocity_noise)
    else:
        data = scans(a.env_type, a.cycles, a.velocity_noise)
        info = "straight drives"
    n, k_rep, n_pass = len(data), a.repeats, a.passes
    versions = {"current": Timed(SafetyShield, ShieldParams, n, {**over, **overrides(a.set, ShieldParams)}, actions)}
    if a.baseline or a.baseline_set:
        base_cls = load_shield_class(a.baseline) if a.baseline else (SafetyShield, ShieldParams)
        versions = {"baseline": Timed(*base_cls, n, {**over, **overrides(a.baseline_set, base_cls[1])}, actions),
                    **versions}
    # each version's decisions against its own one-call-per-cycle run (the repeats must not change them)
    checked = k_rep * n_pass > 1 or a.refine or len(versions) > 1
    refs = {name: tm.make() for name, tm in versions.items()} if checked else {}
    ref_decisions: dict[str, list[tuple[int, bool, bool, int, int]]] = {name: [] for name in refs}

    def one_pass(reps: np.ndarray) -> None:
        """The whole sequence on fresh shields (the same states as any pass), cycle i run reps[i] times."""
        for tm in versions.values():
            tm.sh = tm.make()
            for c in data[:50]:  # warm-up (caches, branch paths), then back to an empty state
                tm.sh.select(c.q, c.ranges, c.angle_min, c.inc, c.v0, c.w0, c.pose, c.t)
            tm.sh.reset()
        for i, c in enumerate(data):
            for tm in versions.values():
                if c.new:
                    tm.sh.reset()
                tm.save()
            for rep in range(int(reps[i])):  # the versions interleaved, run by run
                for tm in versions.values():
                    tm.run(i, rep > 0, c)
            for name, ref in refs.items():
                if len(ref_decisions[name]) == i:
                    if c.new:
                        ref.reset()
                    ref_decisions[name].append(decision_key(ref.select(c.q, c.ranges, c.angle_min, c.inc, c.v0,
                                                                       c.w0, c.pose, c.t)))

    for _ in range(n_pass):
        one_pass(np.full(n, k_rep))
    if a.refine:  # one more pass: the slowest 5 % of cycles (any version's minimum) run --refine more times
        slowest = np.zeros(n, bool)
        for tm in versions.values():
            slowest |= tm.wall >= np.percentile(tm.wall, 95)
        one_pass(np.where(slowest, a.refine, 1))
    for name, tm in versions.items():
        us = tm.first
        label = f" [{name}]" if len(versions) > 1 else ""
        print(f"shield cycle ({a.env_type}, {info}, {n} scans of {data[0].ranges.size} beams, {len(actions)} actions, "
              f"{ShieldParams().steps} steps, velocity noise {a.velocity_noise:g}){label}: median {np.median(us):.1f} "
              f"us, p99 {np.percentile(us, 99):.1f} us, max {us.max():.1f} us; moving obstacles tracked per cycle: "
              f"{tm.n_moving.sum() / n:.1f}")
        if name in refs and tm.decisions != ref_decisions[name]:
            bad = next(i for i, (x, y) in enumerate(zip(tm.decisions, ref_decisions[name], strict=True)) if x != y)
            raise SystemExit(f"bench_shield: [{name}] cycle {bad} decided {tm.decisions[bad]}, one call per cycle "
                             f"{ref_decisions[name][bad]}")
    if k_rep * n_pass == 1 and not a.refine:
        return
    runs = f"{k_rep} repeats x {n_pass} passes" if n_pass > 1 else f"{k_rep} repeats"
    if a.refine:
        runs += f" (+ a pass with {a.refine} runs of the slowest 5 %)"
    for name, tm in versions.items():
        best = tm.wall
        print(f"[{name}] min of {runs} per cycle, wall us: {pct(best)}; thread CPU us (min of them): "
              f"{pct(tm.cpu)}; fallback {tm.fallback.mean():.1%} of cycles, escape {tm.escape.mean():.1%}, "
              f"candidate segments {tm.n_segments.mean():.1f} per cycle")
        breakdown(tm, best)
    if len(versions) > 1:
        ratio = versions["current"].wall / versions["baseline"].wall
        print(f"current / baseline per cycle (min of {runs}): median {np.median(ratio):.2f}, "
              f"p1 {np.percentile(ratio, 1):.2f}, p99 {np.percentile(ratio, 99):.2f}")


if __name__ == "__main__":
    main()
