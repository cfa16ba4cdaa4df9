"""hdlrm-eval --shield on with some [shield] parameters changed: the ablations of docs/shield.md.

    python bench/shield_ablation.py --env-type maze --episodes 500 [--humans 10] [--json F] [KEY=VALUE ...]

Runs exactly what ``hdlrm-eval --policy deploy/policy.onnx --env-type T --episodes N --seed S --guidance map
--shield on`` runs (the same ``run_fast``, map guidance and ``ShieldedPolicy``), with the shield parameters of
``shield_params`` (the [shield] defaults with the simulated robot's radius and limits) overridden by the
``KEY=VALUE`` arguments (Python literals, e.g. ``foreground_only=True ttc_min_s=0.5``); with no overrides its
numbers equal hdlrm-eval's. Prints SR, frame CR, collision and timeout episodes.
"""

from __future__ import annotations

import argparse
import ast
import json
from dataclasses import replace

from hdlrm.runtime.control.shield import ShieldedPolicy
from hdlrm.sim_bridge.evaluation.cli import make_eval_policy, run_fast, shield_params, world_overrides
from hdlrm.sim_bridge.fast.guidance import SimGuidanceConfig
from hdlrm.sim_bridge.task.metrics import summarise
from hdlrm.sim_bridge.worlds import default_config


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env-type", default="maze")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--humans", type=int, default=None)
    ap.add_argument("--policy", default="deploy/policy.onnx")
    ap.add_argument("--json", default=None, help="write the summary record here")
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    a = ap.parse_args()
    kv = {k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in a.overrides)}
    params = replace(shield_params(default_config(a.env_type).robot), **kv)
    policy = ShieldedPolicy(make_eval_policy(a.policy, a.env_type, False), params)  # type: ignore[arg-type]
    recs, _ = run_fast(policy, a.env_type, a.episodes, a.seed, 16, guidance="map", guidance_cfg=SimGuidanceConfig(),
                       world_config=world_overrides(a.env_type, a.humans))
    r = summarise(recs, f"shield {' '.join(a.overrides)}".strip(), a.env_type, a.seed)
    r["shield_overrides"] = kv
    print(f"{a.env_type} {'' if a.humans is None else f'humans={a.humans} '}{' '.join(a.overrides) or '(defaults)'}: "
          f"SR {100 * r['success_rate']:.1f} % CR {100 * r['collision_rate_frames']:.3f} % collision episodes "
          f"{100 * r['collision_rate_episodes']:.1f} % timeouts {100 * r['timeout_rate']:.1f} %")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)


if __name__ == "__main__":
    main()
