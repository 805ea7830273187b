"""The number the search minimises, and the certificate gate in front of it.

score = mean over every (robot, error signal, metric window) of ln(RMS / RMS at the base gains)
      + effort_weight · max(0, ln E) + LIMIT_WEIGHT · max(0, ln E − ln effort_limit)

with E the worst robot's effort ratio (:func:`labctl.tuning.evaluate.worst_effort`: ω RMS and
per-tick command change against the base gains). 0 is the base gains; −ln 2 halves every error
at the same effort. A run that diverged scores :data:`DIVERGED_SCORE`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from labctl.profile import Profile
from labctl.tuning.evaluate import Evaluation, worst_effort

LIMIT_WEIGHT = 20.0
DIVERGED_SCORE = 50.0
UNCERTIFIED_SCORE = 100.0
"""What a candidate the certificate refuses is told it scores (it is never simulated)."""


@dataclass(frozen=True)
class Score:
    """A candidate's score and its parts: ``tracking`` (mean log error ratio), ``effort`` (worst ratio)."""

    value: float
    tracking: float
    effort: float
    bounded: bool


def score(candidate: Evaluation, base: Evaluation, effort_weight: float = 1.0, effort_limit: float = 1.2) -> Score:
    """The objective of a seed-averaged candidate against the seed-averaged base (same seeds)."""
    if not candidate.bounded:
        return Score(DIVERGED_SCORE, math.inf, math.inf, False)
    logs = [
        math.log(max(candidate.errors[k], 1e-12) / max(v, 1e-12))
        for k, v in base.errors.items()
        if k in candidate.errors and math.isfinite(v)
    ]
    tracking = sum(logs) / len(logs) if logs else 0.0
    effort = worst_effort(candidate, base)
    over = math.log(effort) if effort > 0.0 else -math.inf
    value = tracking + effort_weight * max(0.0, over) + LIMIT_WEIGHT * max(0.0, over - math.log(effort_limit))
    return Score(value, tracking, effort, True)


MARGINS = ("spectral_radius", "gain_margin_db", "phase_margin_deg", "delay_margin_ticks")
"""The certificate's figures kept per loop (robot, channel): spectral radius [-], gain margin [dB],
phase margin [deg], delay margin [ticks]."""


@dataclass(frozen=True)
class Verdict:
    """The stability certificate's word on a profile: ``failures`` one line per refused loop,
    ``margins`` per loop (robot, channel and :data:`MARGINS`)."""

    passed: bool
    failures: list[str] = field(default_factory=list)
    margins: list[dict] = field(default_factory=list)


def certify(profile: Profile) -> Verdict:
    """:func:`labctl.stability.certify_profile` on ``profile``, as a :class:`Verdict`."""
    from labctl.stability import certify_profile

    cert = certify_profile(profile)
    margins = [{"robot": loop.robot, "channel": loop.channel, **{k: float(getattr(loop, k)) for k in MARGINS}}
               for loop in cert.loops]
    return Verdict(bool(cert.passed), [loop.summary() for loop in cert.failures()], margins)
