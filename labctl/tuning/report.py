"""Before/after: the base and the tuned gains on seeds the search never saw, and the tuned
profile as YAML with a header saying how it was made."""

from __future__ import annotations

import math
from dataclasses import dataclass

import yaml

from labctl.profile import Profile
from labctl.tuning.evaluate import Evaluation, effort_ratios
from labctl.tuning.objective import Verdict, certify
from labctl.tuning.search import TuneResult, TuneSettings, evaluate_seeds, seed_pool
from labctl.tuning.space import SECTIONS

CHECK_SEED_BASE = 1000
"""Check seeds are CHECK_SEED_BASE, +1, …: disjoint from the tuning seeds (the profile's seed, +1, …)."""


@dataclass(frozen=True)
class Comparison:
    """Base and tuned profiles on ``seeds``: seed-averaged evaluations, effort ratios per robot
    (tuned over base), certificate verdicts."""

    seeds: tuple[int, ...]
    base: Evaluation
    tuned: Evaluation
    effort: dict[str, dict[str, float]]
    base_verdict: Verdict
    tuned_verdict: Verdict

    def worst_effort(self) -> float:
        return max(r["effort"] for r in self.effort.values())


def check_seeds(n: int) -> tuple[int, ...]:
    return tuple(range(CHECK_SEED_BASE, CHECK_SEED_BASE + n))


def compare(base: Profile, tuned: Profile, seeds: tuple[int, ...], jobs: int) -> Comparison:
    """Simulate both profiles on ``seeds`` (``jobs`` workers) and certify both."""
    with seed_pool(min(jobs, len(seeds))) as pool:
        before = evaluate_seeds(base.model_dump(mode="json"), seeds, pool)
        after = evaluate_seeds(tuned.model_dump(mode="json"), seeds, pool)
    return Comparison(seeds, before, after, effort_ratios(after, before), certify(base), certify(tuned))


def rows(cmp: Comparison) -> list[tuple[str, str, str]]:
    """(quantity, base, tuned) rows: RMS per robot, signal and window [mm, mrad], effort ratios,
    the certificate's worst margins."""
    out = []
    for (robot, signal, window), value in cmp.base.errors.items():
        unit = "mm" if signal in ("position", "distance") else "mrad"
        out.append((f"{robot} {signal} RMS {window} [{unit}]", f"{1e3 * value:.3f}",
                    f"{1e3 * cmp.tuned.errors[(robot, signal, window)]:.3f}"))
    for robot, ratio in cmp.effort.items():
        out.append((f"{robot} effort ratio (ω RMS, per-tick change)", "1.00 (1.00, 1.00)",
                    f"{ratio['effort']:.2f} ({ratio['omega']:.2f}, {ratio['step']:.2f})"))
    for key, worst in (("spectral_radius", max), ("gain_margin_db", min), ("phase_margin_deg", min),
                       ("delay_margin_ticks", min)):
        out.append((f"certificate: {'max' if worst is max else 'min'} {key}",
                    _fmt(worst(m[key] for m in cmp.base_verdict.margins)),
                    _fmt(worst(m[key] for m in cmp.tuned_verdict.margins))))
    out.append(("certificate", _passed(cmp.base_verdict), _passed(cmp.tuned_verdict)))
    return out


def comparison_json(cmp: Comparison) -> dict:
    def errors(e: Evaluation) -> list[dict]:
        return [{"robot": r, "signal": s, "window": w, "rms": v} for (r, s, w), v in e.errors.items()]

    return {
        "seeds": list(cmp.seeds),
        "base": {"errors": errors(cmp.base), "bounded": cmp.base.bounded, "certified": cmp.base_verdict.passed,
                 "margins": cmp.base_verdict.margins},
        "tuned": {"errors": errors(cmp.tuned), "bounded": cmp.tuned.bounded, "certified": cmp.tuned_verdict.passed,
                  "margins": cmp.tuned_verdict.margins},
        "effort": cmp.effort,
        "worst_effort": cmp.worst_effort(),
    }


def tuned_yaml(result: TuneResult, settings: TuneSettings, cmp: Comparison, command: str) -> str:
    """The tuned profile as YAML: the base file's own fields with the tuned gain sections, under a
    comment header (how it was searched, what it scored on the check seeds, how to reproduce it)."""
    data = result.base.model_dump(mode="json", exclude_unset=True)
    tuned = result.tuned.model_dump(mode="json")
    data["name"] = result.tuned.name
    data["description"] = f"{result.base.name} with gains tuned by labctl tune (how: the header above)"
    for role in settings.roles:
        data[SECTIONS[role]] = tuned[SECTIONS[role]]
    leader = next(r for r, _, _ in cmp.base.errors)
    windows = ", ".join(
        f"{w} {1e3 * cmp.base.errors[k]:.2f} -> {1e3 * cmp.tuned.errors[k]:.2f} mm"
        for k in cmp.base.errors if k[0] == leader for w in [k[2]]
    )
    counters = result.progress
    limits = f" (with {', '.join(f'{k} {v:g}' for k, v in settings.limits)})" if settings.limits else ""
    header = [
        (f"Tuned by `labctl tune` from {result.base.name}: optuna TPE (sampler seed {settings.sampler_seed}), "
         f"{counters.total} trials on seeds {seed_span(settings.seeds)}"),
        (f"({counters.uncertified} refused by the stability certificate{limits} before simulating, {counters.diverged} "
         f"diverged, {counters.over_effort_limit} over the effort limit); tuned: {', '.join(SECTIONS[r] for r in settings.roles)}."),
        "Objective: mean ln(RMS / RMS at the base gains) over every robot, error signal and metric window,",
        (f"+ {settings.effort_weight:g} max(0, ln E) + 20 max(0, ln E - ln {settings.effort_limit:g}); E = the worst "
         "robot's effort ratio, max(omega RMS, per-tick command change)."),
        f"Checked on seeds {seed_span(cmp.seeds)} (not tuned on), measured error as `labctl sim` reports it:",
        f"  leader {leader} position RMS {windows}; effort ratio {cmp.worst_effort():.2f}.",
        f"Reproduce: {command}",
    ]
    body = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, allow_unicode=True, width=120)
    return "".join(f"# {line}\n" for line in header) + body


def seed_span(seeds: tuple[int, ...]) -> str:
    """``1-4`` for seeds 1, 2, 3, 4 (consecutive)."""
    return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


def _fmt(v: float) -> str:
    return "inf" if math.isinf(v) else f"{v:.4g}"


def _passed(v: Verdict) -> str:
    return "passed" if v.passed else f"refused ({len(v.failures)} loops)"

