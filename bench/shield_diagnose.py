"""Why does the safety shield let the robot near walls, and why does it cost successes? Per-frame diagnosis.

    python bench/shield_diagnose.py --env-type maze --episodes 100 [--json out.json]

Runs the fast simulator's evaluation loop (the same VecNavSim, map guidance and ShieldedPolicy as
``hdlrm-eval --shield on --guidance map``), once with the shield and once without (same scenario seeds), and
records for every frame whose clearance (robot surface to the nearest obstacle surface, the frame CR of
sim_bridge/task/metrics.py) is below 0.1 m what the shield did in the cycle that led there:

* how many actions were admissible, whether the shield overrode the policy, whether the fallback ran;
* what the shield predicted: the chosen action's rollout position after one control period (compared with
  the pose the simulator then reached: kinematic model mismatch) and its clearance to the scan's points
  there (raw 720 beams, compared with the simulator's true clearance: sensing mismatch);
* whether the robot was already inside the margin before the step (the per-point "do not come > 1 cm
  closer" rule), and whether the nearest scan sector was taken for a moving obstacle;
* the kind of the nearest obstacle (wall / wall_tip = the free end of a zero-width wall / cylinder / pedestrian).

and for every scenario the shield turns from a success into a failure: how it failed, how many cycles had no
admissible action, how often the choice switched between fallback and policy.
"""

from __future__ import annotations

import argparse
import ast
import collections
import json
import math
from dataclasses import replace
from typing import Any

import numpy as np

from hdlrm.runtime.control.shield import SafetyShield, ShieldedPolicy
from hdlrm.sim_bridge.evaluation.cli import make_eval_policy, shield_params
from hdlrm.sim_bridge.fast.guidance import SimGuidance, SimGuidanceConfig, for_model
from hdlrm.sim_bridge.fast.vec_env import NEAR_CONTACT_M, VecNavSim, episode_seed
from hdlrm.sim_bridge.worlds import default_config
from hdlrm.sim_bridge.worlds.geometry import free_wall_ends


def nearest_kind(sim: VecNavSim, i: int) -> tuple[str, float]:
    """(kind, clearance) of the obstacle nearest robot i: the simulator's own distance computation per kind."""
    x, y = sim.pose[i, 0], sim.pose[i, 1]
    w = sim.walls[i]
    dx, dy = w[:, 2] - w[:, 0], w[:, 3] - w[:, 1]
    ll = dx * dx + dy * dy
    t = np.clip(((x - w[:, 0]) * dx + (y - w[:, 1]) * dy) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    d_wall = float(np.hypot(x - w[:, 0] - t * dx, y - w[:, 1] - t * dy).min(initial=np.inf))
    c = sim.cyls[i]
    d_cyl = float((np.hypot(x - c[:, 0], y - c[:, 1]) - c[:, 2]).min(initial=np.inf))
    p = sim.peds
    d_ped = float(np.where(p.active[i], np.hypot(x - p.pos[i, :, 0], y - p.pos[i, :, 1]) - p.radius[i],
                           np.inf).min(initial=np.inf))
    kinds = {"wall": d_wall, "cylinder": d_cyl, "pedestrian": d_ped}
    k = min(kinds, key=lambda n: kinds[n])
    clearance = kinds[k] - sim.robot.radius
    if k == "wall" and free_wall_tip(w, ll, t, x, y):
        k = "wall_tip"
    return k, clearance


def free_wall_tip(w: np.ndarray, ll: np.ndarray, t: np.ndarray, x: float, y: float) -> bool:
    """Is the wall point nearest (x, y) the free end of a zero-width segment (an end on no other segment)? Such
    a tip is invisible to the LiDAR end-on (docs/worlds.md, "Wall thickness"); with ``wall_thickness`` > 0 a
    wall's ends are the short edges of its rectangle and nothing is a tip."""
    real = ll > 0  # the batch pads each env's walls with zero-length segments
    d = np.where(real, np.hypot(x - w[:, 0] - t * (w[:, 2] - w[:, 0]), y - w[:, 1] - t * (w[:, 3] - w[:, 1])), np.inf)
    j = int(d.argmin())
    if t[j] not in (0.0, 1.0):
        return False
    return bool(free_wall_ends(w)[j, int(t[j] == 1.0)])


def scan_clearance(ranges: np.ndarray, a_min: float, inc: float, x: float, y: float, radius: float) -> float:
    """Surface clearance of a robot at (x, y) (robot frame of the scan) to every finite scan point."""
    ang = a_min + inc * np.arange(len(ranges))
    ok = np.isfinite(ranges)
    px, py = ranges[ok] * np.cos(ang[ok]), ranges[ok] * np.sin(ang[ok])
    return float(np.hypot(px - x, py - y).min(initial=np.inf)) - radius


def run(env_type: str, episodes: int, seed: int, shield: bool, policy_path: str, n_envs: int = 16,
        params: Any = None, trace: frozenset[int] = frozenset()) -> dict[str, Any]:
    policy = make_eval_policy(policy_path, env_type, False)
    sp = params or shield_params(default_config(env_type).robot)
    shielded = ShieldedPolicy(policy, sp)  # type: ignore[arg-type]
    # the same shield without the moving-obstacle tracker: what the static points alone allow
    static_only = ShieldedPolicy(policy, replace(sp, track_moving=False))  # type: ignore[arg-type]
    m = policy.meta
    n = min(n_envs, episodes)
    sim = VecNavSim(n, env_type, seed, list(m.actions), split="eval", scan_spec=m.scan, state_spec=m.state,
                    image=m.image, control_period_s=m.control_period_s)
    obs = sim.reset()
    shielded.reset(n)
    static_only.reset(n)
    guide = SimGuidance("map", n, for_model(SimGuidanceConfig(), m))
    actions = np.asarray(m.actions, dtype=np.float64)
    first, last = episode_seed("eval", seed, 0), episode_seed("eval", seed, episodes - 1)
    episodes_out: dict[int, dict[str, Any]] = {}
    contact_frames: list[dict[str, Any]] = []
    # per-env running episode stats
    stats = [collections.Counter() for _ in range(n)]
    prev_fb = np.zeros(n, bool)
    moving_masks: dict[int, np.ndarray] = {}

    orig_moving = SafetyShield._moving

    def spy_moving(self: SafetyShield, g: Any, rf: np.ndarray, z: np.ndarray, pose: Any, t: float) -> Any:
        out = orig_moving(self, g, rf, z, pose, t)
        mask = self._mover_mask()  # the movers' sectors, built on demand
        moving_masks[id(self)] = mask if mask is not None else np.zeros(len(rf), bool)
        return out

    SafetyShield._moving = spy_moving  # type: ignore[method-assign]
    try:
        while len(episodes_out) < episodes:
            raw = sim.raw_observation()
            o = guide.apply(sim, {**raw, **obs})
            q = np.asarray(shielded.inner.q_values(o["scan"], o["state"], o.get("image")), dtype=np.float64)
            best = q.argmax(axis=1)
            if shield:
                ok = shielded.vec.admissible(o)
                ok_static = static_only.vec.admissible(o)
                cand = shielded.vec.candidates(ok, q)
                idx = shielded.vec.choose(q, cand)
            else:
                ok = np.ones_like(q, bool)
                ok_static = ok
                idx = best
            fb = ~ok.any(axis=1)
            v = np.where(idx >= 0, actions[np.maximum(idx, 0), 0], 0.0)
            w = np.where(idx >= 0, actions[np.maximum(idx, 0), 1], 0.0)
            before = []
            for i in range(n):
                sh = shielded.vec.shields[i]
                r = raw["ranges"][i]
                pre_clear = nearest_kind(sim, i)[1]
                pred = None
                if shield and idx[i] >= 0:
                    sh._ensure_rollouts()
                    px, py = float(sh._xy[0, 0, idx[i]]), float(sh._xy[1, 0, idx[i]])
                    pred = (px, py, scan_clearance(r, float(raw["angle_min"]), float(raw["angle_increment"]), px,
                                                   py, sp.robot_radius_m))
                mm = moving_masks.get(id(sh))
                sector_min = None
                nearest_moving = False
                if mm is not None and len(mm):
                    pooled = np.minimum.reduceat(np.minimum(r, 1e3), np.arange(0, len(r), len(r) // len(mm)))
                    j = int(pooled.argmin())
                    nearest_moving = bool(mm[j])
                    sector_min = float(pooled[j])
                before.append((pre_clear, pred, tuple(sim.pose[i]), nearest_moving, sector_min))
                s = stats[i]
                s["cycles"] += 1
                s["fallback"] += int(fb[i])
                s["fallback_static_ok"] += int(fb[i] and ok_static[i].any())
                s["argmax_blocked_by_moving_only"] += int(ok_static[i, best[i]] and not ok[i, best[i]])
                s["argmax_blocked"] += int(not ok[i, best[i]])
                s["override"] += int(idx[i] != best[i])
                s["n_adm"] += int(ok[i].sum())
                s["switch"] += int(fb[i] != prev_fb[i])
                s["speed_sum"] += float(sim.vel[i, 0])
                s["stopped"] += int(abs(sim.vel[i, 0]) < 0.05)
            prev_fb = fb
            for i in range(n):
                if int(sim.ep_seed[i]) in trace:
                    sh = shielded.vec.shields[i]
                    kind, cl = nearest_kind(sim, i)
                    mc = sh.min_clearance if shield else np.zeros(len(actions))
                    print(f"{int(sim.ep_seed[i])} t={sim.t[i]:5.1f} xy=({sim.pose[i, 0]:.2f},{sim.pose[i, 1]:.2f},"
                          f"{sim.pose[i, 2]:+.2f}) v=({sim.vel[i, 0]:.2f},{sim.vel[i, 1]:+.2f}) cl={cl:.3f}{kind[0]} "
                          f"adm={int(ok[i].sum()):2d} fb={int(fb[i])} best={tuple(actions[best[i]])} "
                          f"ch={tuple(actions[idx[i]])} mov={int(shielded.vec.n_moving[i])} "
                          f"minclear(ch)={mc[idx[i]]:.3f} max={mc.max():.3f}")
            prev_seed = sim.ep_seed.copy()
            obs, _, _, _, info = sim.step_velocity(v, w)
            clear = info["min_clearance"]
            fpose = info["final_pose"]
            for i in range(n):
                s_ = int(prev_seed[i])
                crossed = (before[i][0] >= sp.margin_m > clear[i]) or (before[i][0] >= NEAR_CONTACT_M > clear[i])
                if (clear[i] < NEAR_CONTACT_M or crossed) and first <= s_ <= last:
                    pre_clear, pred, pose0, nearest_moving, sector_min = before[i]
                    # the nearest obstacle kind at the pose reached (before an auto-reset moved the robot)
                    saved = sim.pose[i].copy()
                    sim.pose[i] = fpose[i]
                    kind, _ = nearest_kind(sim, i) if not info["done"][i] else ("?", 0.0)
                    sim.pose[i] = saved
                    rec: dict[str, Any] = {
                        "seed": s_, "clearance": float(clear[i]), "pre_clearance": pre_clear, "kind": kind,
                        "n_admissible": int(ok[i].sum()), "n_admissible_static": int(ok_static[i].sum()),
                        "fallback": bool(fb[i]), "override": bool(idx[i] != best[i]),
                        "action": int(idx[i]), "argmax": int(best[i]), "nearest_sector_moving": nearest_moving,
                        "inside_margin_before": bool(pre_clear < sp.margin_m), "done": bool(info["done"][i]),
                        "collision": bool(info["collision"][i]),
                        "entered_margin": bool(pre_clear >= sp.margin_m > clear[i]),
                        "entered_contact": bool(pre_clear >= NEAR_CONTACT_M > clear[i]),
                    }
                    if pred is not None:
                        # the rollout's step-1 point in the world frame vs the pose the simulator reached
                        c, s = math.cos(pose0[2]), math.sin(pose0[2])
                        wx, wy = pose0[0] + c * pred[0] - s * pred[1], pose0[1] + s * pred[0] + c * pred[1]
                        rec["kin_err_m"] = float(math.hypot(wx - fpose[i][0], wy - fpose[i][1]))
                        rec["pred_scan_clearance"] = pred[2]
                    contact_frames.append(rec)
                if info["done"][i]:
                    s_ = int(info["episode"]["seed"][i])
                    st = stats[i]
                    if first <= s_ <= last and s_ not in episodes_out:
                        ep = info["episode"]
                        episodes_out[s_] = {
                            "success": bool(ep["success"][i]), "collision": bool(ep["collision"][i]),
                            "timeout": bool(ep["timeout"][i]), "frames": int(ep["frames"][i]),
                            "contact_frames": int(ep["contact_frames"][i]), "time_s": float(ep["time_s"][i]),
                            "fallback_cycles": st["fallback"], "fallback_static_ok": st["fallback_static_ok"],
                            "argmax_blocked": st["argmax_blocked"],
                            "argmax_blocked_by_moving_only": st["argmax_blocked_by_moving_only"],
                            "override_cycles": st["override"],
                            "fallback_switches": st["switch"], "mean_admissible": st["n_adm"] / max(st["cycles"], 1),
                            "mean_speed": st["speed_sum"] / max(st["cycles"], 1), "stopped_cycles": st["stopped"],
                        }
                    stats[i] = collections.Counter()
    finally:
        SafetyShield._moving = orig_moving  # type: ignore[method-assign]
    return {"episodes": episodes_out, "contact_frames": contact_frames}


def _entry_stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What the shield did in the cycles that took the robot across a clearance line."""
    return {"n": len(rows), "fallback": sum(r["fallback"] for r in rows),
            "fallback_static_ok": sum(r["fallback"] and r["n_admissible_static"] > 0 for r in rows),
            "nearest_sector_moving": sum(r["nearest_sector_moving"] for r in rows),
            "by_kind": dict(collections.Counter(r["kind"] for r in rows)),
            "pred_step1_below_line": sum(r.get("pred_scan_clearance", 1.0) < (NEAR_CONTACT_M if r["entered_contact"]
                                                                               else 0.15) for r in rows)}


def summary(on: dict[str, Any], off: dict[str, Any] | None) -> dict[str, Any]:
    eps = on["episodes"]
    frames = sum(e["frames"] for e in eps.values())
    entries = [r for r in on["contact_frames"] if r["entered_margin"] or r["entered_contact"]]
    cf = [r for r in on["contact_frames"] if r["clearance"] < NEAR_CONTACT_M]
    out: dict[str, Any] = {
        "sr": np.mean([e["success"] for e in eps.values()]),
        "timeouts": sum(e["timeout"] for e in eps.values()), "collisions": sum(e["collision"] for e in eps.values()),
        "cr_frames_pct": 100 * len(cf) / max(frames, 1), "contact_frames": len(cf),
        "by_kind": collections.Counter(r["kind"] for r in cf),
        "fallback": sum(r["fallback"] for r in cf), "override": sum(r["override"] for r in cf),
        "inside_margin_before": sum(r["inside_margin_before"] for r in cf),
        "nearest_sector_moving": sum(r["nearest_sector_moving"] for r in cf),
        "pred_below_0.1": sum(r.get("pred_scan_clearance", 1) < NEAR_CONTACT_M for r in cf),
        "pred_above_margin": sum(r.get("pred_scan_clearance", 0) >= 0.15 for r in cf),
        "kin_err_max_m": max([r.get("kin_err_m", 0.0) for r in cf], default=0.0),
        "episodes_with_contact": len({r["seed"] for r in cf}),
        "margin_entries": _entry_stats([r for r in entries if r["entered_margin"]]),
        "contact_entries": _entry_stats([r for r in entries if r["entered_contact"]]),
    }
    if off is not None:
        lost = [s for s, e in eps.items() if not e["success"] and off["episodes"].get(s, {}).get("success")]
        gained = [s for s, e in eps.items() if e["success"] and not off["episodes"].get(s, {}).get("success", True)]
        out["lost"] = {s: eps[s] for s in lost}
        out["lost_sum"] = {k: sum(eps[s][k] for s in lost) for k in ("frames", "fallback_cycles", "fallback_static_ok",
                                                                     "argmax_blocked", "argmax_blocked_by_moving_only",
                                                                     "stopped_cycles", "timeout", "collision")}
        out["all_sum"] = {k: sum(e[k] for e in eps.values())
                          for k in ("frames", "fallback_cycles", "fallback_static_ok", "argmax_blocked",
                                    "argmax_blocked_by_moving_only")}
        out["gained"] = gained
        offf = sum(e["frames"] for e in off["episodes"].values())
        out["off_cr_frames_pct"] = 100 * len(off["contact_frames"]) / max(offf, 1)
        out["off_sr"] = np.mean([e["success"] for e in off["episodes"].values()])
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env-type", default="maze")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="deploy/policy.onnx")
    ap.add_argument("--json", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a shield parameter (Python literal), e.g. --set fallback='\"least_bad\"'")
    ap.add_argument("--no-off", action="store_true", help="skip the run without the shield")
    ap.add_argument("--trace", type=int, action="append", default=[], help="print every cycle of this scenario seed")
    a = ap.parse_args()
    params = replace(shield_params(default_config(a.env_type).robot),
                     **{k: ast.literal_eval(v) for k, v in (kv.split("=", 1) for kv in a.set)})
    on = run(a.env_type, a.episodes, a.seed, True, a.policy, params=params, trace=frozenset(a.trace))
    off = None if a.no_off else run(a.env_type, a.episodes, a.seed, False, a.policy)
    s = summary(on, off)
    print(json.dumps(s, indent=1, default=str))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"summary": s, "on": on, "off": off}, f, default=str)


if __name__ == "__main__":
    main()
