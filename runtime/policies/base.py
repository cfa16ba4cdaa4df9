"""The ``Policy`` interface: named observations in, a velocity command out.

Every navigation policy -- the learned ONNX Q-network, the rule-based DWA / APF / greedy planners, a plugin
-- implements :class:`Policy`, so the same object drives the fast simulator, the pybullet bridge and the real
runtime :class:`~hdlrm.runtime.control.loop.ControlLoop`. Policies are found by name in the
``hdlrm.policies`` entry-point group (:func:`load_policy`); a name ending in ``.onnx`` is a model file for the
``onnx`` entry.

Observations are a mapping of named arrays, batched over N robots (N = 1 on a robot). A policy reads the
names it needs and ignores the rest:

=================  ======================================================================================
``scan``           (N, K, B) float32 model scan stack (:mod:`hdlrm.runtime.contract.observation`)
``state``          (N, 5) float32 model state vector
``image``          (N, C, H, W) float32 camera input (only if the metadata declares one)
``ranges``         (N, n) LaserScan ranges in metres in the robot frame, +inf for 'no return'
``angle_min``      angle of ``ranges[:, 0]`` in the robot frame (rad)
``angle_increment`` beam spacing (rad)
``range_min`` / ``range_max``  sensor limits (m)
``pose``           (N, 3) odometry x, y, yaw (m, rad)
``velocity``       (N, 2) measured v, omega (m/s, rad/s)
``goal``           (N, 2) goal x, y in the odometry frame (m)
=================  ======================================================================================
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hdlrm.runtime.contract.errors import RegistryError
from hdlrm.runtime.contract.model_meta import PolicyMetadata
from hdlrm.runtime.registry import POLICIES, load

#: Names of the observations (see the module docstring).
OBS_SCAN, OBS_STATE, OBS_IMAGE = "scan", "state", "image"
OBS_RANGES, OBS_POSE, OBS_VELOCITY, OBS_GOAL = "ranges", "pose", "velocity", "goal"
OBS_ANGLE_MIN, OBS_ANGLE_INCREMENT, OBS_RANGE_MIN, OBS_RANGE_MAX = (
    "angle_min",
    "angle_increment",
    "range_min",
    "range_max",
)

#: A mapping of observation name -> array (or scalar for the scan geometry).
Observations = Mapping[str, Any]

#: Entry-point name of the ONNX Q-network policy (what a ``*.onnx`` policy spec loads).
ONNX_POLICY = "onnx"


@dataclass(frozen=True, slots=True)
class Action:
    """A batched velocity command: ``v`` (N,) m/s, ``omega`` (N,) rad/s, and for a policy with a discrete
    action table the chosen row ``index`` (N,) (None for continuous planners)."""

    v: np.ndarray
    omega: np.ndarray
    index: np.ndarray | None = None


@runtime_checkable
class Policy(Protocol):
    """A navigation policy.

    ``meta`` is the observation contract the policy expects (scan / state / image specs, control period,
    action table, name and version); ``weights_sha256`` identifies learned weights ("" for a planner).
    """

    @property
    def name(self) -> str:
        """Short label (file stem of a model, planner name) for tables and logs."""
        ...

    @property
    def meta(self) -> PolicyMetadata: ...

    @property
    def weights_sha256(self) -> str: ...

    def reset(self, n_envs: int) -> None:
        """Start a new episode for ``n_envs`` robots (planners with memory clear it here)."""
        ...

    def act(self, obs: Observations) -> Action:
        """The command for each of the N robots in ``obs``."""
        ...

    def describe(self) -> str:
        """One line for logs: what the policy is and what it expects."""
        ...


class PolicyFactory(Protocol):
    """What a ``hdlrm.policies`` entry point refers to.

    ``source`` is the model file for learned policies (None for planners); ``robot`` carries the limits a
    planner respects (attributes ``radius``, ``v_max``, ``omega_max``, ``accel_max``, ``alpha_max``; None: the
    default robot); ``control_period_s`` is the period the policy is called at (None: its own default).
    """

    def __call__(
        self, source: str | None = None, *, robot: Any = None, control_period_s: float | None = None
    ) -> Policy: ...


def split_spec(spec: str | Path) -> tuple[str, str | None]:
    """``"dwa"`` -> ("dwa", None); ``"models/policy.onnx"`` -> ("onnx", "models/policy.onnx");
    ``"name:source"`` -> ("name", "source") for a plugin that takes a file of its own."""
    s = str(spec)
    if s.endswith(".onnx"):
        return ONNX_POLICY, s
    name, sep, source = s.partition(":")
    return (name, source) if sep and source else (s, None)


def load_policy(spec: str | Path, *, robot: Any = None, control_period_s: float | None = None) -> Policy:
    """Build the policy ``spec`` names (see :func:`split_spec`) through the ``hdlrm.policies`` registry.

    Raises RegistryError for an unknown name, the factory's own errors (e.g. PolicyLoadError) otherwise.
    """
    name, source = split_spec(spec)
    try:
        factory = load(POLICIES, name, what="policy", hint="install the package that provides it")
    except RegistryError:
        path = Path(str(spec))
        if source is None and (path.exists() or len(path.parts) > 1 or path.suffix):
            # a file path, not a policy name: say what is wrong with the file, not "unknown policy"
            what = "is a directory" if path.is_dir() else "does not exist" if not path.exists() \
                else "is not an .onnx file"
            hint = " (a .pt checkpoint: export it first, hdlrm-export CKPT --out policy.onnx)" \
                if path.suffix == ".pt" else ""
            raise RegistryError(f"model {spec} {what}: --model takes an exported .onnx file or a policy "
                                f"name{hint}") from None
        raise
    if not callable(factory):
        raise RegistryError(f"hdlrm.policies entry '{name}' is not callable")
    policy = factory(source, robot=robot, control_period_s=control_period_s)
    if not isinstance(policy, Policy):
        raise RegistryError(f"hdlrm.policies entry '{name}' returned {type(policy).__name__}, not a Policy")
    return policy


def observations(
    scan: np.ndarray,
    state: np.ndarray,
    image: np.ndarray | None,
    ranges: np.ndarray,
    angle_min: float,
    angle_increment: float,
    range_min: float,
    range_max: float,
    pose: tuple[float, float, float],
    velocity: tuple[float, float],
    goal: tuple[float, float],
) -> dict[str, Any]:
    """The observation mapping of one robot (N = 1), as the runtime loop hands it to any policy: the model
    inputs (``scan`` (K, B), ``state`` (5,), ``image`` (C, H, W) or None; a batch axis is added) and the raw
    LaserScan (cleaned ranges in metres, angles in the robot frame), odometry and goal."""
    obs: dict[str, Any] = {
        OBS_SCAN: scan[None],
        OBS_STATE: state[None],
        OBS_RANGES: ranges[None],
        OBS_ANGLE_MIN: float(angle_min),
        OBS_ANGLE_INCREMENT: float(angle_increment),
        OBS_RANGE_MIN: float(range_min),
        OBS_RANGE_MAX: float(range_max),
        OBS_POSE: np.array([pose], dtype=np.float64),
        OBS_VELOCITY: np.array([velocity], dtype=np.float64),
        OBS_GOAL: np.array([goal], dtype=np.float64),
    }
    if image is not None:
        obs[OBS_IMAGE] = image[None]
    return obs
