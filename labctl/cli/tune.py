"""``labctl tune``: the ADRC gains searched on the simulator (needs the extra ``labctl[tune]``)."""

from __future__ import annotations

import math
import os
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from labctl.cli.common import JsonFlag, app, check_writable, err_console, fail_with, human, resolve_profile
from labctl.cli.conventions import emit_json, errors_only, examples
from labctl.errors import LabctlError

TUNE_KEYS = ("ok", "profile", "out", "trials", "seeds", "sampler_seed", "counters", "best", "comparison", "wall_s")


@app.command(epilog=examples(
    "labctl tune paper-exp1-adrc --trials 48 --seeds 2 --limit min_phase_margin_deg=46 --out exp1-tuned.yaml",
    "labctl tune paper-exp2-adrc --robots leader --trials 40 --json",
    json_keys=f"{', '.join(TUNE_KEYS)}.",
))
def tune(
    profile: Annotated[str, typer.Argument(help="Profile file or profile name whose gains to tune.", metavar="PROFILE")],
    trials: Annotated[int, typer.Option(min=1, max=100000, help="Candidates to try per tuned role (each certified, then simulated).")] = 60,
    seeds: Annotated[int, typer.Option(min=1, max=100, help="Noise seeds per candidate: the profile's seed, +1, …")] = 4,
    jobs: Annotated[int, typer.Option(min=0, max=256, help="Worker processes simulating the seeds (0: the CPUs, at most --seeds).")] = 0,
    out: Annotated[Path | None, typer.Option(help="Where to write the tuned profile (default: <name>-tuned.yaml here).")] = None,
    robots: Annotated[list[str] | None, typer.Option(help="Gains to tune: leader, followers, or a robot (its role's gains); repeatable. Default: all.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the optimiser's sampler (a run is reproducible from it).")] = 0,
    check_seeds: Annotated[int, typer.Option(min=1, max=100, help="Seeds (1000, 1001, …, never tuned on) for the before/after table.")] = 5,
    max_effort: Annotated[float, typer.Option(min=1.0, max=100.0, help="Effort ratio (ω RMS, per-tick change, vs the base gains) above which a candidate is penalised hard.")] = 1.2,
    effort_weight: Annotated[float, typer.Option(min=0.0, max=100.0, help="Weight of ln(effort ratio) above 1 in the objective.")] = 1.0,
    limit: Annotated[list[str] | None, typer.Option(help="A certificate limit the candidates must meet, beyond the profile's, e.g. min_phase_margin_deg=45; repeatable.")] = None,
    per_channel: Annotated[bool, typer.Option("--per-channel", help="Search ζ, ω, W̄ of each channel apart (default: one value for both channels of a role).")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress lines.")] = False,
    as_json: JsonFlag = False,
) -> None:
    """Search the ADRC gains (ζ, ω, W̄ per role or per channel, extended states m; the leader's, then the
    followers') on the simulator over several seeds: minimise the tracking errors with a penalty on control
    effort, every candidate certified stable first. Writes the tuned profile and a before/after table on
    unseen seeds."""
    from labctl.extras import require
    from labctl.tuning import OPTUNA

    try:
        require("labctl tune", OPTUNA)
        base = resolve_profile(profile)
        if base.controller != "adrc":
            raise LabctlError(f"{base.name}: controller is {base.controller!r}; labctl tune searches ADRC gains (controller: adrc)")
        from labctl.tuning.space import roles_for

        roles = roles_for(base, robots)
        limits = certificate_limits(base, limit or [])
    except LabctlError as exc:
        raise fail_with(exc) from None
    from labctl.tuning.report import check_seeds as check_seed_list
    from labctl.tuning.report import compare, comparison_json, rows, seed_span, tuned_yaml
    from labctl.tuning.search import TuneSettings, tuned_name
    from labctl.tuning.search import tune as run_search
    from labctl.tuning.space import describe

    tuning_seeds = tuple(base.seed + i for i in range(seeds))
    unseen = check_seed_list(check_seeds)
    workers = jobs or min(os.cpu_count() or 1, seeds)
    settings = TuneSettings(roles, trials, tuning_seeds, workers, seed, effort_weight, max_effort, per_channel, limits)
    target = out or Path(f"{tuned_name(base.name)}.yaml")
    try:
        check_writable("--out", target)
    except LabctlError as exc:
        raise fail_with(exc) from None
    show = not (quiet or errors_only())
    every = max(1, trials // 20)
    last_best: list[int] = []

    def progress(state) -> None:
        best = state.best
        improved = best is not None and last_best[-1:] != [best.number]
        if best is not None:
            last_best.append(best.number)
        if show and (improved or state.done % every == 0 or state.done == state.total):
            err_console.print(
                f"trial {state.done}/{state.total}: best #{best.number} score {best.score.value:+.3f}, effort "
                f"{best.score.effort:.2f}× ({describe(best.params)}); refused {state.uncertified}, "
                f"diverged {state.diverged}, over effort {state.over_effort_limit}" if best else
                f"trial {state.done}/{state.total}: no certified candidate yet ({state.uncertified} refused)",
                highlight=False, markup=False,
            )

    try:
        result = run_search(base, settings, progress)
        if show:
            err_console.print(f"checking base and tuned gains on seeds {seed_span(unseen)} …", highlight=False, markup=False)
        cmp = compare(base, result.tuned, unseen, workers)
    except LabctlError as exc:
        raise fail_with(exc) from None
    command = "labctl tune " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["tune"] else "labctl tune"
    try:
        target.write_text(tuned_yaml(result, settings, cmp, command))
    except OSError as exc:
        raise fail_with(LabctlError(f"cannot write the tuned profile to {target}: {exc.strerror or exc}")) from None
    table = Table(title=f"{escape(base.name)}: base vs tuned gains on seeds {seed_span(unseen)}", header_style="bold")
    for column, justify in (("", "left"), ("base", "right"), ("tuned", "right")):
        table.add_column(column, justify=justify)
    for row in rows(cmp):
        table.add_row(*(escape(c) for c in row))
    human(as_json).print(table)
    err_console.print(f"{result.tuned.name}: {describe(result.best.params)} → {target} "
                      f"({result.progress.done} trials in {result.wall_s:.0f} s)", highlight=False, markup=False)
    ok = cmp.tuned_verdict.passed and cmp.tuned.bounded
    if as_json:
        emit_json({
            "ok": ok, "profile": base.name, "out": str(target), "trials": trials, "seeds": list(tuning_seeds),
            "sampler_seed": seed, "wall_s": result.wall_s,
            "counters": {"done": result.progress.done, "uncertified": result.progress.uncertified,
                         "diverged": result.progress.diverged, "over_effort_limit": result.progress.over_effort_limit},
            "best": {"number": result.best.number, "params": result.best.params, "score": result.best.score.value,
                     "tracking": result.best.score.tracking, "effort": result.best.score.effort},
            "comparison": comparison_json(cmp),
        })
    if not ok:
        raise typer.Exit(1)


def certificate_limits(base, items: list[str]) -> tuple[tuple[str, float], ...]:
    """``KEY=VALUE`` certificate limits, checked against the profile's ``certificate`` section."""
    from labctl.profile import parse_profile
    from labctl.tuning.search import with_limits

    known = tuple(type(base.certificate).model_fields)
    limits = []
    for item in items:
        key, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if math.isfinite(number):
            limits.append((key.strip(), number))
        else:
            sep = ""
        if not sep:
            raise LabctlError(f"--limit {item[:80]!r}: expected KEY=NUMBER, e.g. min_phase_margin_deg=45")
        if key.strip() not in known:
            raise LabctlError(f"--limit {key.strip()[:80]!r}: not a certificate limit (expected one of {', '.join(known)})")
    tightened = parse_profile(with_limits(base.model_dump(mode="json"), tuple(limits)), "--limit").certificate
    for key, _ in limits:
        own, wanted = getattr(base.certificate, key), getattr(tightened, key)
        if (wanted > own) if key.startswith("max_") else (wanted < own):
            raise LabctlError(f"--limit {key}={wanted:g} is looser than the profile's certificate.{key} = {own:g}; "
                              "a limit here may only tighten it (the tuned profile keeps the profile's own)")
    return tuple(limits)
