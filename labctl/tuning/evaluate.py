"""One candidate on the simulator: its tracking errors and control effort over one seed, pure.

:func:`evaluate_seed` runs the closed loop (``labctl.sim.experiment.simulate``, no session) and
reduces its log to an :class:`Evaluation`: RMS of every error signal over the profile's metric
windows (leader position error [m], follower distance [m] and angle [rad] errors, measured —
what ``labctl sim`` reports) and the effort of each robot's applied command (v [m/s], ω [rad/s]):
ω RMS and the RMS of the per-tick change of v and of ω over the whole run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labctl.metrics import EFFORT_KEYS, effort_ratio, profile_metrics, run_is_bounded
from labctl.metrics import command_effort as metrics_effort
from labctl.profile import Profile, parse_profile
from labctl.runlog import RunLog


@dataclass(frozen=True)
class Evaluation:
    """What one run (or the mean of several) scores: ``errors[(robot, signal, window)]`` RMS (m or
    rad) and ``effort[(robot, key)]`` for ``key`` in :data:`EFFORT_KEYS`; ``bounded`` is False when
    the run diverged (``labctl sim``'s DIVERGED)."""

    errors: dict[tuple[str, str, str], float]
    effort: dict[tuple[str, str], float]
    bounded: bool


def command_effort(log: RunLog) -> dict[tuple[str, str], float]:
    """:func:`labctl.metrics.command_effort` keyed ``(robot, key)``."""
    return {(robot, k): v for robot, figures in metrics_effort(log).items() for k, v in figures.items()}


def summarize(log: RunLog, profile: Profile) -> Evaluation:
    """The run's errors per metric window and its command effort."""
    errors = {
        (rm.robot, sig.signal, key): value
        for rm in profile_metrics(log, profile)
        for sig in rm.signals
        for key, value in sig.rms.items()
    }
    bounded = run_is_bounded(log) and all(math.isfinite(v) for v in errors.values())
    return Evaluation(errors, command_effort(log), bounded)


def evaluate_seed(profile_data: dict, seed: int) -> Evaluation:
    """Simulate the profile (a ``model_dump(mode="json")`` mapping, so it crosses process
    boundaries) with noise seed ``seed``; deterministic in (profile, seed)."""
    from labctl.sim.experiment import simulate

    profile = parse_profile({**profile_data, "seed": seed}, f"{profile_data.get('name')} (seed {seed})")
    return summarize(simulate(profile), profile)


def mean_evaluation(runs: list[Evaluation]) -> Evaluation:
    """Seed-averaged errors and effort (the mean of each RMS over the runs); bounded if all were."""
    keys_e, keys_u = runs[0].errors, runs[0].effort
    return Evaluation(
        {k: float(np.mean([r.errors[k] for r in runs])) for k in keys_e},
        {k: float(np.mean([r.effort[k] for r in runs])) for k in keys_u},
        all(r.bounded for r in runs),
    )


def effort_ratios(candidate: Evaluation, base: Evaluation) -> dict[str, dict[str, float]]:
    """Per robot, :func:`labctl.metrics.effort_ratio` of the candidate's effort over the base's."""
    robots = dict.fromkeys(r for r, _ in base.effort)
    return {
        robot: effort_ratio({k: candidate.effort[(robot, k)] for k in EFFORT_KEYS}, {k: base.effort[(robot, k)] for k in EFFORT_KEYS})
        for robot in robots
    }


def worst_effort(candidate: Evaluation, base: Evaluation) -> float:
    """The largest effort ratio over the robots (1.0: the base's effort)."""
    return max(r["effort"] for r in effort_ratios(candidate, base).values())
