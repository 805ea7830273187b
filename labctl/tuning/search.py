"""The search: optuna's TPE sampler over :mod:`labctl.tuning.space`, every candidate certified
(:func:`labctl.tuning.objective.certify`) before it is simulated, the seeds of each candidate
simulated in parallel (a process pool of ``jobs`` workers). Trials run one after the other, so a
run depends only on the profile, the seeds and ``sampler_seed``, not on ``jobs``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from multiprocessing import get_context

from labctl.errors import LabctlError
from labctl.profile import Profile, parse_profile
from labctl.tuning.evaluate import Evaluation, evaluate_seed, mean_evaluation
from labctl.tuning.objective import UNCERTIFIED_SCORE, Score, Verdict, certify, score
from labctl.tuning.space import GAINS, Bounds, candidate_data, keys, params_of

ISSUE_HINTS = ({"zeta": 1.0, "omega": 20.0, "wbar": 1.2, "extended_states": 2},)
"""Starting points besides the base gains (queued in the study of their m, for each tuned role):
issue 13's ζ = 1, ω = 20, m = 2 (the leader under 1 mm at about the paper's effort; the
certificate judges it like any candidate: at 20 ms lag and one tick of delay its phase margin is short)."""


@dataclass(frozen=True)
class TuneSettings:
    """What to search and how hard: ``trials`` candidates, each on ``seeds`` noise seeds."""

    roles: tuple[str, ...]
    trials: int = 60
    seeds: tuple[int, ...] = (1, 2, 3, 4)
    jobs: int = 2
    sampler_seed: int = 0
    effort_weight: float = 1.0
    effort_limit: float = 1.2
    per_channel: bool = False
    limits: tuple[tuple[str, float], ...] = ()
    """Certificate limits the candidates must meet beyond the profile's own ``certificate`` section
    (e.g. ``(("min_phase_margin_deg", 45.0),)``: room above the defaults); the tuned profile keeps its own."""
    bounds: Bounds = field(default_factory=Bounds)


@dataclass
class Trial:
    """One candidate: its parameters, the certificate's verdict, its score (None if refused)."""

    number: int
    params: dict[str, float | int]
    verdict: Verdict
    score: Score | None = None
    evaluation: Evaluation | None = None


@dataclass
class Progress:
    """Counters of a search in progress (every rejection is counted)."""

    done: int = 0
    total: int = 0
    uncertified: int = 0
    diverged: int = 0
    over_effort_limit: int = 0
    best: Trial | None = None


@dataclass
class TuneResult:
    """The best certified candidate and how the search got there."""

    base: Profile
    tuned: Profile
    best: Trial
    base_evaluation: Evaluation
    progress: Progress
    trials: list[Trial] = field(default_factory=list)
    wall_s: float = 0.0


@contextmanager
def seed_pool(jobs: int) -> Iterator[Executor | None]:
    """A process pool of ``jobs`` workers (spawned: no state is inherited), or None for ``jobs`` ≤ 1."""
    if jobs <= 1:
        yield None
        return
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        yield pool


def evaluate_seeds(data: dict, seeds: tuple[int, ...], pool: Executor | None) -> Evaluation:
    """The profile data simulated once per seed (in the pool when there is one), seed-averaged."""
    if pool is None:
        runs = [evaluate_seed(data, s) for s in seeds]
    else:
        runs = list(pool.map(evaluate_seed, [data] * len(seeds), seeds))
    return mean_evaluation(runs)


def tuned_name(name: str) -> str:
    """``<name>-tuned`` (within the 64 characters of a profile name)."""
    return f"{name[:58]}-tuned"


def with_limits(data: dict, limits: tuple[tuple[str, float], ...]) -> dict:
    """Profile data whose ``certificate`` section has ``limits`` on top of its own."""
    if not limits:
        return data
    return {**data, "certificate": {**(data.get("certificate") or {}), **dict(limits)}}


def suggest(trial, role: str, m: int, settings: TuneSettings) -> dict[str, float | int]:
    """The optuna trial's gains for one role at m extended states (log-uniform)."""
    params: dict[str, float | int] = {}
    for name in GAINS:
        low, high = getattr(settings.bounds, name)
        for key in keys(role, name, settings.per_channel):
            params[key] = trial.suggest_float(key, low, high, log=True)
    params[f"{role}.extended_states"] = m
    return params


def starting_points(current: dict[str, float | int], role: str, m: int, settings: TuneSettings) -> list[dict[str, float]]:
    """The role's gains so far at m extended states, then those of :data:`ISSUE_HINTS` with this m
    (clipped to the bounds)."""
    own = {k: float(v) for k, v in current.items() if k.startswith(f"{role}.") and not k.endswith(".extended_states")}
    points = [own]
    for hint in ISSUE_HINTS:
        if hint.get("extended_states") != m:
            continue
        point = dict(own)
        for name in GAINS:
            if name in hint:
                low, high = getattr(settings.bounds, name)
                point.update(dict.fromkeys(keys(role, name, settings.per_channel), min(max(hint[name], low), high)))
        points.append(point)
    return list({tuple(sorted(p.items())): p for p in points}.values())


def budget(trials: int, choices: int) -> int:
    """Trials per m in the first round: a quarter of a role's budget spread over the m values
    (at least 2 each, at most what there is); the rest goes to the m that did best."""
    return max(2, trials // (4 * choices)) if trials >= 2 * choices else max(1, trials // choices)


def tune(base: Profile, settings: TuneSettings, progress: Callable[[Progress], None] | None = None) -> TuneResult:
    """Search the gains of ``settings.roles``, one role after the other (the leader first: the
    followers track its motion), ``settings.trials`` candidates each; every score is against the
    base gains. Per role, m is enumerated: one TPE study of the continuous gains per m, a first
    round for each, the rest of the budget for the m that did best. The result is the best
    certified candidate.

    Raises LabctlError when the base gains themselves diverge or no candidate was certified.
    """
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    t0 = time.perf_counter()
    base_data = base.model_dump(mode="json")
    counters = Progress(total=settings.trials * len(settings.roles))
    trials: list[Trial] = []
    current = params_of(base, settings.roles, settings.per_channel)
    m_values = range(settings.bounds.extended_states[0], settings.bounds.extended_states[1] + 1)
    with seed_pool(settings.jobs) as pool:
        base_eval = evaluate_seeds(base_data, settings.seeds, pool)
        if not base_eval.bounded:
            raise LabctlError(f"{base.name}: the base gains diverge on the simulator; nothing to tune from")

        def objective(ot, role: str, m: int) -> float:
            params = {**current, **suggest(ot, role, m, settings)}
            data = candidate_data(base_data, params)
            verdict = certify(parse_profile(with_limits(data, settings.limits), f"{base.name} trial {len(trials)}"))
            trial = Trial(len(trials), params, verdict)
            trials.append(trial)
            ot.set_constraint("certified", 0.0 if verdict.passed else 1.0)
            if not verdict.passed:
                counters.uncertified += 1
                return UNCERTIFIED_SCORE
            trial.evaluation = evaluate_seeds(data, settings.seeds, pool)
            trial.score = score(trial.evaluation, base_eval, settings.effort_weight, settings.effort_limit)
            counters.diverged += not trial.score.bounded
            counters.over_effort_limit += trial.score.bounded and trial.score.effort > settings.effort_limit
            if counters.best is None or trial.score.value < counters.best.score.value:  # type: ignore[union-attr]
                counters.best = trial
            return trial.score.value

        def report(study, frozen) -> None:
            counters.done += 1
            if progress is not None:
                progress(counters)

        for stage, role in enumerate(settings.roles):
            left = settings.trials
            studies, best_of = {}, {}
            for m in m_values:
                sampler = optuna.samplers.TPESampler(seed=settings.sampler_seed + 10 * stage + m, n_startup_trials=5,
                                                     multivariate=True)
                studies[m] = optuna.create_study(direction="minimize", sampler=sampler)
                for point in starting_points(current, role, m, settings):
                    studies[m].enqueue_trial(point)
            for m in m_values:
                n = min(budget(settings.trials, len(m_values)), left)
                studies[m].optimize(partial(objective, role=role, m=m), n_trials=n, callbacks=[report])
                left -= n
                best_of[m] = min((t.score.value for t in trials[-n:] if t.score is not None), default=UNCERTIFIED_SCORE)
            chosen = min(best_of, key=lambda m: best_of[m])
            if left > 0:
                studies[chosen].optimize(partial(objective, role=role, m=chosen), n_trials=left, callbacks=[report])
            if counters.best is not None:
                current = dict(counters.best.params)
    best = counters.best
    if best is None:
        raise LabctlError(f"{base.name}: none of {counters.total} candidates passed the stability certificate")
    tuned = parse_profile({**candidate_data(base_data, best.params), "name": tuned_name(base.name)}, f"{base.name} tuned")
    return TuneResult(base, tuned, best, base_eval, counters, trials, time.perf_counter() - t0)
