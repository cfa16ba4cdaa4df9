"""The safety shield's exact shortcuts against the computations they skip.

runtime/control/shield.py skips work where it cannot change a result: steps_clear from the admissibility check's
first steps when every action violates there, moving discs culled per step, the tracker's nearest-centroid search
in numpy when there are many pairs. tests/runtime/test_shield_equivalence.py holds the decisions to a stored
record; these tests compare each shortcut with the computation it replaces on the same scenes, so that a
shortcut that stops being exact fails here even where the record's decisions happen not to move.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from hdlrm.runtime.control import shield
from hdlrm.runtime.control.shield import SafetyShield, ShieldParams


def _equivalence() -> ModuleType:
    """tests/runtime/test_shield_equivalence.py (its scenes and record), loaded from its path."""
    path = Path(__file__).parent / "test_shield_equivalence.py"
    spec = importlib.util.spec_from_file_location("shield_equivalence_scenes", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


EQ = _equivalence()
SCENES = EQ.scenes()
def cycles(sh: SafetyShield) -> Iterator[None]:
    """Run the shield's admissibility check on every scene of the record in turn (resets where the record has
    them), yielding after each so that a test can inspect the shield's state."""
    for r, pose, t, v0, w0, reset in SCENES:
        if reset:
            sh.reset()
        sh.admissible(r, -math.pi, 2 * math.pi / r.size, v0, w0, pose, t)
        yield


VARIANTS: list[dict[str, Any]] = [{}, {"moving_rule": "passive"}, {"moving_margin_scale": 0.5}, {"ttc_min_s": 0.5}]


@pytest.mark.parametrize("variant", VARIANTS)
def test_steps_clear_from_the_first_steps_equals_the_whole_horizon(variant: dict[str, Any]) -> None:
    sh = SafetyShield(EQ.ACTIONS, ShieldParams(**variant))
    used = 0
    for _ in cycles(sh):
        if sh._last_near is None:
            continue
        early = sh._steps_clear_early(sh._last_mviol)
        if early is None:
            continue
        used += 1
        early = early.copy()
        sh._steps_clear_early = lambda mviol: None  # type: ignore[method-assign]  # the whole-horizon path
        try:
            whole = sh._compute_steps_clear().copy()
        finally:
            del sh._steps_clear_early
        assert np.array_equal(early, whole), (early, whole)
        assert int(early.max()) < sh._k_static  # (it applies where every action violates within ttc_min_s)
    assert used >= 5  # the scenes have fallback cycles where it applies


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_per_step_disc_cull_leaves_out_only_discs_that_cannot_violate(variant: dict[str, Any]) -> None:
    """The discs' violations with the cull equal those of every tracked disc, none left out."""
    params = ShieldParams(**variant)
    sh = SafetyShield(EQ.ACTIONS, params)
    culled = with_movers = 0
    for _ in cycles(sh):
        if sh._last_movers is None:
            continue
        with_movers += 1
        mz, mvel, mrad, gap, _ = sh._last_movers
        sh._ensure_rollouts()
        mpos = mvel[:, None] * sh.t + mz[:, None]
        dm = np.abs(sh._trajectory() - mpos[:, :, None])
        thr = np.minimum(gap - (params.robot_radius_m + 0.01), params.moving_margin_scale * params.margin_m)
        every = np.logical_or.reduce(dm < (mrad + params.robot_radius_m + thr)[:, None, None], axis=0)
        got = sh._last_mviol if sh._last_mviol is not None else np.zeros_like(every)
        assert np.array_equal(got, every)
        culled += int(sh._last_mviol is None or (dm.min(axis=(1, 2)) > 2.0).any())
    assert with_movers >= 20 and culled >= 5  # tracked people, some of them far enough to be left out


def test_the_numpy_nearest_centroid_search_equals_the_python_one() -> None:
    rng = np.random.default_rng(3)
    sh = SafetyShield(EQ.ACTIONS, ShieldParams())
    for _ in range(200):
        cur = rng.uniform(-4, 4, 8) + 1j * rng.uniform(-4, 4, 8)
        prev = (rng.uniform(-4, 4, 7) + 1j * rng.uniform(-4, 4, 7)).tolist()
        sh._prev_ca = np.array(prev)
        nearest = sh._nearest(cur, prev)
        python = []
        for c in cur.tolist():
            dist = [abs(c - b) for b in prev]
            python.append(dist.index(min(dist)))
        assert nearest == python
    # two previous centroids at the same distance (a tie, or one numpy may round otherwise): the Python search
    prev = [1 + 0j, -1 + 0j, 3 + 3j]
    sh._prev_ca = np.array(prev)
    assert sh._nearest(np.array([0j, 2 + 2j]), prev) is None


def test_the_numpy_nearest_search_decides_as_recorded(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the numpy search for every match (not only from 30 pairs), the shield still decides as recorded."""
    monkeypatch.setattr(shield, "_MATCH_PAIRS_NUMPY", 1)
    golden = np.load(EQ.GOLDEN)
    got = EQ.record(shield)
    for key in ("ok", "cand", "decision", "steps_clear"):
        assert np.array_equal(got[key], golden[key]), key


def test_the_tied_actions_static_clearance_equals_the_whole_tables() -> None:
    """The least-bad tie-break computes the static clearance of the tied actions alone: the same values as
    static_min_clearance over the whole table, on every scene with points near, for several subsets."""
    sh = SafetyShield(EQ.ACTIONS)
    rng = np.random.default_rng(5)
    used = 0
    for _ in cycles(sh):
        if sh._last_near is None:
            continue
        used += 1
        subsets = [np.arange(len(EQ.ACTIONS)), np.sort(rng.choice(len(EQ.ACTIONS), 3, replace=False))]
        parts = [sh._static_clearance_of(idx) for idx in subsets]  # before the whole table is cached
        whole = sh.static_min_clearance.copy()
        for idx, part in zip(subsets, parts, strict=True):
            np.testing.assert_allclose(part, whole[idx], rtol=0, atol=1e-12)
    assert used >= 10
