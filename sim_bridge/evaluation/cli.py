"""``hdlrm-eval``: evaluate a policy (DWA, APF, greedy or an ONNX file) on the evaluation seeds.

Episode k of env type T with ``--seed S`` is scenario ``make_scenario(T, 1_000_000 + S + k)``; training
only ever uses scenario seeds below 1_000_000 (see hdlrm.sim_bridge.fast.vec_env.episode_seed), so the two
never overlap. Every policy sees the same scenarios, so tables compare like with like. Two runs' scenario sets
are disjoint only when their seeds differ by at least the episode count (``--seed 1`` and ``--seed 2`` with
1000 episodes share 999 scenarios): independent samples need seeds that far apart.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from hdlrm.runtime.cli_common import Progress, add_common_arguments, configure_logging, missing_extra, write_json
from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.contract.errors import EXIT_BAD_INPUT, HdlrmError, exit_code, one_line
from hdlrm.runtime.control.shield import ShieldedPolicy, ShieldParams, params_from_config
from hdlrm.runtime.policies.base import Policy, load_policy
from hdlrm.runtime.registry import SIM_BACKENDS, load
from hdlrm.sim_bridge.fast.guidance import GUIDANCE_MODES, SimGuidance, SimGuidanceConfig, for_model
from hdlrm.sim_bridge.fast.vec_env import VecNavSim, episode_seed, eval_seed_error
from hdlrm.sim_bridge.task.metrics import EpisodeRecord, format_table, min_ped_distance, summarise
from hdlrm.sim_bridge.worlds import ENV_TYPES, Scenario, WorldConfig, default_config

#: A trace: scenario seed -> {"scenario": Scenario, "xy": (T, 2) robot path, "peds": per-step (P, 2) positions}
Traces = dict[int, dict[str, Any]]

log = logging.getLogger(__name__)


def run_fast(policy: Policy, env_type: str, episodes: int, seed: int = 0, n_envs: int = 16,
             progress: Any = None, trace_seeds: Sequence[int] = (), guidance: str = "none",
             guidance_cfg: SimGuidanceConfig | None = None,
             world_config: WorldConfig | None = None) -> tuple[list[EpisodeRecord], Traces]:
    """Run ``episodes`` evaluation episodes in the fast simulator.

    ``guidance``: "none" (the policy sees the goal), "map" (sub-goals along a path planned on the world's
    true occupancy grid) or "online" (on a map built from the simulated scans); see
    :mod:`hdlrm.sim_bridge.fast.guidance`.

    ``world_config``: the world type's config with overrides (:func:`world_overrides`), None = its file.

    Returns (records ordered by seed, traces: scenario seed -> (Scenario, (T, 2) robot xy, (T, P, 2) peds)).
    """
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    n = min(n_envs, episodes)
    m = policy.meta  # the observation contract: the sim builds exactly the inputs the policy was made for
    sim = VecNavSim(n, env_type, seed, list(m.actions), split="eval", scan_spec=m.scan, state_spec=m.state,
                    image=m.image, control_period_s=m.control_period_s,
                    world_config=None if world_config is None else {env_type: world_config})
    obs = sim.reset()
    policy.reset(n)
    guide = SimGuidance(guidance, n, for_model(guidance_cfg, m))
    first, last = episode_seed("eval", seed, 0), episode_seed("eval", seed, episodes - 1)
    records: dict[int, EpisodeRecord] = {}
    wanted = {episode_seed("eval", seed, k) for k in trace_seeds}
    traces: Traces = {}

    crowd: dict[int, int] = {}  # scenario seed -> people placed, when the config is overridden (--humans)

    def start_trace(i: int) -> None:
        s = int(sim.ep_seed[i])
        if world_config is not None and first <= s <= last:
            crowd.setdefault(s, sim.scenario(i).peds.count)
        if s in wanted and s not in traces:
            traces[s] = {"scenario": sim.scenario(i), "xy": [sim.pose[i, :2].copy()],
                         "peds": [sim.peds.pos[i, : sim.scenario(i).peds.count].copy()]}

    for i in range(n):
        start_trace(i)
    while len(records) < episodes:
        act = policy.act(guide.apply(sim, {**sim.raw_observation(), **obs}))
        v, w = act.v, act.omega
        prev_seed = sim.ep_seed.copy()
        obs, _, _, _, info = sim.step_velocity(v, w)
        episode_changed(policy, sim.ep_seed != prev_seed)
        ep = info["episode"]
        for i in range(n):
            s = int(prev_seed[i])
            if s in traces and not traces[s].get("done"):
                pose = info["final_pose"][i] if info["done"][i] else sim.pose[i, :2]
                traces[s]["xy"].append(np.array(pose[:2]))
                k = traces[s]["scenario"].peds.count
                traces[s]["peds"].append(info["final_peds"][i, :k] if info["done"][i] else sim.peds.pos[i, :k])
                if info["done"][i]:
                    traces[s]["done"] = True
                    traces[s]["outcome"] = ("goal" if ep["success"][i] else "collision" if ep["collision"][i]
                                            else "timeout")
        for i in map(int, np.nonzero(info["done"])[0]):
            s = int(ep["seed"][i])
            if first <= s <= last and s not in records:
                records[s] = EpisodeRecord.from_mapping({**{k: a[i] for k, a in ep.items()}, "env_type": env_type})
                if progress is not None:
                    progress.update(1)
            start_trace(i)
    out = {s: {"scenario": t["scenario"], "xy": np.array(t["xy"]), "peds": t["peds"], "outcome": t.get("outcome")}
           for s, t in traces.items()}
    warn_fewer_people(env_type, world_config, list(crowd.values()))
    return [records[s] for s in sorted(records)], out


def warn_fewer_people(env_type: str, world_config: WorldConfig | None, counts: Sequence[int]) -> None:
    """Say so when scenarios hold fewer people than the config asks for: a crowd circle saturates (its
    rejection sampling gives up, sim_bridge/worlds/layouts/crowd.py), so "--humans 30" in circle_crossing
    places about 21; without this a table labelled n=30 would silently describe a sparser crowd."""
    if world_config is None or not counts:
        return
    asked = world_config.n_peds[0]
    if min(counts) < asked:
        log.warning("%s: %d of %d scenarios hold fewer people than the %d asked for (%d-%d, mean %.1f): the "
                    "placement saturates (docs/worlds.md)", env_type, sum(c < asked for c in counts), len(counts),
                    asked, min(counts), max(counts), float(np.mean(counts)))


def episode_changed(policy: Policy, rows: np.ndarray) -> None:
    """Tell a policy with per-env memory which envs of a vectorised simulator started a new episode
    (``rows`` (N,) bool): a shielded policy forgets their obstacle tracks (ShieldedPolicy.reset_tracks), so
    an episode that starts near where the last one ended does not inherit its moving obstacles."""
    hook = getattr(policy, "reset_tracks", None)
    if callable(hook) and rows.any():
        hook(rows)


#: ``hdlrm.sim_backends`` entry names of the evaluation backends other than the built-in fast one
EVAL_BACKENDS = {"pybullet": "eval.pybullet", "loop": "eval.loop"}


def world_overrides(env_type: str, humans: int | None = None, awareness: float | None = None,
                    ped_model: str | None = None) -> WorldConfig | None:
    """The world type's config with ``--humans`` (exact count), ``--awareness`` (robot awareness, 0..1) and
    ``--ped-model`` (crowd worlds: "social" -> cross by social force, "rvo" -> reciprocal velocity obstacles)
    applied; None when nothing is overridden. Scenario seeds keep their RNG stream, so the same k gives the
    same layout and start/goal."""
    if humans is None and awareness is None and ped_model is None:
        return None
    cfg = default_config(env_type)
    if humans is not None:
        if humans < 0:
            raise ValueError("--humans must be >= 0")
        cfg = replace(cfg, n_peds=(humans, humans))
    if awareness is not None:
        if not 0.0 <= awareness <= 1.0:
            raise ValueError("--awareness must lie in [0, 1]")
        cfg = replace(cfg, ped_robot_awareness=awareness)
    if ped_model is not None:
        if not env_type.endswith("_crossing"):
            raise ValueError(f"--ped-model applies to the crowd-crossing worlds, not '{env_type}'")
        cfg = replace(cfg, ped_behaviours={"cross" if ped_model == "social" else "rvo": 1.0})
    return cfg


def shield_params(robot: Any) -> ShieldParams:
    """The runtime's [shield] defaults with the simulated robot's radius and acceleration limits."""
    return replace(params_from_config(RuntimeConfig().shield), robot_radius_m=float(robot.radius),
                   accel_max_mps2=float(robot.accel_max), alpha_max_radps2=float(robot.alpha_max))


def run_backend(policy_spec: str, env_type: str, episodes: int, seed: int, backend: str,
                **kw: Any) -> list[EpisodeRecord]:
    """The pybullet / loop backends, found in the ``hdlrm.sim_backends`` registry (imported only when asked
    for, so the fast backend runs without pybullet). Raises RegistryError if the backend is unavailable."""
    evaluate = cast(Callable[..., Sequence[Any]], load(
        SIM_BACKENDS, EVAL_BACKENDS.get(backend, backend), what="evaluation backend",
        hint="install the simulator extra: pip install 'hdlrm[sim]'"))
    recs = evaluate(policy_spec, env_type, episodes, seed, **kw)
    return [EpisodeRecord.from_mapping(r) for r in recs]


def plot_trajectories(path: Path, traces_by_policy: dict[str, Traces], title: str = "") -> None:
    """Figure 3 style: a few scenarios, each policy's robot path over the map, pedestrian tracks faint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    seeds = sorted({s for tr in traces_by_policy.values() for s in tr})
    if not seeds:
        raise ValueError("nothing to plot")
    fig, axes = plt.subplots(1, len(seeds), figsize=(4.2 * len(seeds), 4.2), squeeze=False)
    colours = ["tab:red", "tab:blue", "tab:green", "tab:orange"]
    for ax, s in zip(axes[0], seeds, strict=True):
        sc: Scenario = next(tr[s]["scenario"] for tr in traces_by_policy.values() if s in tr)
        for x1, y1, x2, y2 in sc.walls:
            ax.plot([x1, x2], [y1, y2], color="k", lw=1.2)
        for cx, cy, hx, hy, yaw in sc.boxes:
            c, sn = np.cos(yaw), np.sin(yaw)
            pts = [(cx + c * a * hx - sn * b * hy, cy + sn * a * hx + c * b * hy)
                   for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            ax.add_patch(Polygon(pts, closed=True, color="0.6"))
        for x, y, r in sc.cylinders:
            ax.add_patch(Circle((x, y), r, color="0.4"))
        for k, (name, tr) in enumerate(traces_by_policy.items()):
            if s not in tr:
                continue
            xy = tr[s]["xy"]
            if k == 0:
                peds = tr[s]["peds"]
                if len(peds) and peds[0].size:
                    arr = np.stack(peds)
                    for p in range(arr.shape[1]):
                        ax.plot(arr[:, p, 0], arr[:, p, 1], color="tab:purple", alpha=0.25, lw=0.8)
            colour = colours[k % len(colours)]
            ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=2, label=name)
            # how the episode ended, at the path's end: x contact, square timeout (the goal's star is a success)
            marker = {"collision": "x", "timeout": "s"}.get(str(tr[s].get("outcome")))
            if marker is not None and len(xy):
                ax.plot(xy[-1, 0], xy[-1, 1], marker, color=colour, ms=11, mew=2.5, fillstyle="none")
        ax.plot(*sc.start[:2], "go", ms=8)
        ax.plot(*sc.goal, "r*", ms=12)
        ax.add_patch(Circle(sc.goal, sc.goal_tolerance, fill=False, color="r", ls="--"))
        ax.set_aspect("equal")
        ends = ", ".join(f"{name}: {tr[s].get('outcome') or '?'}" for name, tr in traces_by_policy.items() if s in tr)
        ax.set_title(f"{sc.env_type} seed {s}\n{ends}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)  # as --json does: a new folder is made, not an error
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hdlrm-eval",
        description="Evaluate a navigation policy on the held-out evaluation scenarios (seeds 1e6 + S + k).",
    )
    p.add_argument("--policy", required=True, help="dwa | apf | greedy | PATH.onnx")
    p.add_argument("--env-type", default="all", choices=[*ENV_TYPES, "all"], help="world type (default all)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per env type (default 100)")
    p.add_argument("--seed", type=int, default=0,
                   help="evaluation seed offset S: episode k is scenario 1_000_000 + S + k, so two runs share "
                        "scenarios unless their seeds differ by at least --episodes (default 0)")
    p.add_argument("--json", metavar="F", help="write one record per env type, with its per-episode records, "
                   "to F (- = standard output)")
    p.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="run each env type as a Ray task: no value = a local Ray, 'auto' or HOST:PORT = a "
                        "cluster (pip install 'hdlrm[cluster]'); same numbers as without (fast backend)")
    p.add_argument("--plot", type=Path, help="PNG of a few trajectories against a baseline")
    p.add_argument("--backend", default="fast", choices=["fast", "pybullet", "loop"],
                   help="fast simulator (default), pybullet physics, or the full runtime loop")
    p.add_argument("--n-envs", type=int, default=16, help="parallel environments (fast backend, default 16)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--record", type=Path, metavar="DIR", help="--backend loop: one MCAP per episode in DIR "
                   "(sensors, decisions, commands, CAN, labels, outcome; docs/recording.md)")
    p.add_argument("--guidance", default="none", choices=list(GUIDANCE_MODES),
                   help="none: the policy sees the goal (default); map: sub-goals along a path planned on the "
                        "world's true occupancy grid; online: on a map built from the scans (every backend)")
    p.add_argument("--lookahead", type=float, default=SimGuidanceConfig.lookahead_m,
                   help="sub-goal distance along the path, m (default %(default)s)")
    p.add_argument("--shield", default="off", choices=["on", "off"],
                   help="put an .onnx policy behind the runtime's safety shield (runtime/control/shield.py, "
                        "[shield] defaults, this robot's radius and limits); default off")
    p.add_argument("--humans", type=int, help="override the number of pedestrians (exact)")
    p.add_argument("--awareness", type=float, help="override the pedestrians' awareness of the robot (0..1)")
    p.add_argument("--ped-model", choices=["social", "rvo"], help="crowd worlds: pedestrian motion model")
    add_common_arguments(p)
    return p


def make_eval_policy(spec: str, env_type: str, shield: bool = False) -> Policy:
    """The policy ``--policy`` names, for the robot of ``env_type``, behind the shield when asked."""
    robot = default_config(env_type).robot
    policy = load_policy(spec, robot=robot)
    if shield:
        if not hasattr(policy, "q_values"):
            raise ValueError(f"--shield on needs a Q-value policy (an .onnx model), not '{spec}'")
        policy = ShieldedPolicy(policy, shield_params(robot))  # type: ignore[arg-type]
    return policy


def argument_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the command line before anything runs (one line), or None.

    Checked up front so that a bad value fails in a second with exit 2, not as a traceback after the whole
    evaluation: a negative ``--seed`` would evaluate training scenarios (seeds below EVAL_SEED_OFFSET), one
    above MAX_EVAL_SEED overflows the int64 scenario seeds; output paths that cannot be written are refused."""
    if args.episodes < 1:
        return "--episodes must be >= 1"
    if args.n_envs < 1:
        return "--n-envs must be >= 1"
    if (seed_error := eval_seed_error(args.seed)) is not None:
        return seed_error
    if args.record is not None and args.backend != "loop":
        return "--record needs --backend loop (the runtime path that makes the messages)"
    if args.record is not None and args.record.exists() and not args.record.is_dir():
        return f"--record {args.record} is a file, not a directory"
    for flag, path in (("--json", args.json), ("--plot", args.plot)):
        if path is not None and str(path) != "-" and Path(path).is_dir():
            return f"{flag} {path} is a directory, not a file"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    configure_logging(args, default="warning")
    bad = argument_error(args)
    if bad is not None:
        print(f"hdlrm-eval: {bad}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.guidance == "none" and args.lookahead != SimGuidanceConfig.lookahead_m:
        log.warning("--lookahead %s has no effect without --guidance map|online", args.lookahead)
    types = list(ENV_TYPES) if args.env_type == "all" else [args.env_type]
    try:
        robot = default_config(types[0]).robot
        policy = make_eval_policy(args.policy, types[0], args.shield == "on")
        world_cfgs = {t: world_overrides(t, args.humans, args.awareness, args.ped_model) for t in types}
        shield = shield_params(robot) if args.shield == "on" else None
        gcfg = SimGuidanceConfig(lookahead_m=args.lookahead)  # ConfigError for a --lookahead out of range
    except Exception as e:  # noqa: BLE001 - unknown policy name, unusable model, bad value: one line, exit 2
        print(f"hdlrm-eval: {one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    label = policy.name if args.policy.endswith(".onnx") else args.policy
    if args.humans is not None or args.awareness is not None or args.ped_model:
        label += "".join(f" {k}={v}" for k, v in (("n", args.humans), ("aw", args.awareness),
                                                   ("ped", args.ped_model)) if v is not None)
    if args.guidance != "none":
        label = f"{label}+{args.guidance}"
    rows: list[dict[str, Any]] = []
    extra: dict[str, dict[str, Any]] = {}
    traces: dict[str, Traces] = {label: {}}
    bar = Progress(args.episodes * len(types), f"eval {label}", unit="ep", disable=args.no_progress)
    records: dict[str, list[EpisodeRecord]] = {}
    if args.ray is not None:
        if args.backend != "fast" or args.plot or args.record:
            print("hdlrm-eval: --ray runs the fast backend without --plot/--record", file=sys.stderr)
            return EXIT_BAD_INPUT
        from hdlrm.sim_bridge.evaluation.distributed import EvalUnit, run_units

        units = [EvalUnit(args.policy, t, args.episodes, args.seed, args.n_envs, args.guidance, args.lookahead,
                          args.shield == "on", args.humans, args.awareness, args.ped_model) for t in types]
        try:
            for t, recs in zip(types, run_units(units, args.ray), strict=True):
                records[t] = recs
                bar.update(len(recs))
        except ModuleNotFoundError as e:
            print(f"hdlrm-eval: {missing_extra(e) or one_line(e)}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except HdlrmError as e:  # e.g. a cluster address nobody answers at
            print(f"hdlrm-eval: {one_line(e)}", file=sys.stderr)
            return exit_code(e)
    try:
        for t in types:
            if t in records:
                recs = records[t]
            elif args.backend == "fast":
                recs, tr = run_fast(policy, t, args.episodes, args.seed, args.n_envs, progress=bar,
                                    trace_seeds=range(3) if args.plot and t == types[0] else (),
                                    guidance=args.guidance, guidance_cfg=gcfg, world_config=world_cfgs[t])
                traces[label].update(tr)
            else:
                try:
                    recs = run_backend(args.policy, t, args.episodes, args.seed, args.backend,
                                       **({} if args.guidance == "none" else {"guidance": args.guidance,
                                                                               "lookahead_m": args.lookahead}),
                                       **({} if args.record is None else {"record_dir": str(args.record)}),
                                       **({} if shield is None else {"shield": shield}),
                                       **({} if world_cfgs[t] is None else {"world_config": world_cfgs[t]}))
                except HdlrmError as e:
                    print(f"hdlrm-eval: {one_line(e)}", file=sys.stderr)
                    return exit_code(e)
                bar.update(len(recs))
            records[t] = recs
            rows.append(summarise(recs, label, t, args.seed))
            extra[t] = {"min_ped_distance": min_ped_distance(recs)}
    finally:
        bar.close()
    if len(rows) > 1:
        rows.append(_average(rows, label, args.seed))
    print(format_table(rows, extra), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        write_json(args.json, [{**r, "records": [e.to_dict() for e in records[r["env_type"]]]}
                               for r in rows if r["env_type"] != "average"])
    if args.plot:
        other = "dwa" if args.policy != "dwa" else "greedy"
        if args.backend != "fast":
            recs, tr = run_fast(policy, types[0], 3, args.seed, trace_seeds=range(3), world_config=world_cfgs[types[0]],
                                guidance=args.guidance, guidance_cfg=gcfg)
            traces[label] = tr
        _, tr2 = run_fast(load_policy(other, robot=robot), types[0], 3, args.seed, trace_seeds=range(3),
                          world_config=world_cfgs[types[0]], guidance=args.guidance, guidance_cfg=gcfg)
        if args.guidance != "none":
            other = f"{other}+{args.guidance}"  # the baseline gets the same sub-goals
        traces[other] = tr2
        plot_trajectories(args.plot, traces, title=f"{label} vs {other} ({types[0]})")
        # beside the table: with --json - standard output holds the JSON document and nothing else
        print(f"trajectories written to {args.plot}", file=sys.stderr if args.json == "-" else sys.stdout)
    return 0


def _average(rows: list[dict[str, Any]], label: str, seed: int) -> dict[str, Any]:
    out: dict[str, Any] = {"policy": label, "env_type": "average", "seed": seed,
                           "episodes": sum(r["episodes"] for r in rows)}
    for k in ("success_rate", "collision_rate_episodes", "collision_rate_frames", "timeout_rate", "path_efficiency",
              "spl", "energy_j", "time_to_goal_s"):
        vals = [r[k] for r in rows if r[k] is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out


if __name__ == "__main__":
    raise SystemExit(main())
