"""``labctl identify``: the plant of a recorded session (lag, delay, scale, noise, slip) for the simulator."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from labctl.cli.common import JsonFlag, app, check_writable, err_console, fail_with, human
from labctl.cli.conventions import emit_json, examples
from labctl.errors import LabctlError

IDENTIFY_KEYS = ("session", "robots", "estimates", "ci_method", "plant", "plant_file", "profile_file")
"""--json of labctl identify; each of estimates: name, value, low, high, unit, identifiable."""
PLANT_FILE = "identified-plant.yaml"


def _shown(value: float, width: float) -> str:
    """``value`` with the decimals its CI width supports (two significant digits of the width)."""
    if not math.isfinite(value):
        return "n/a"
    if width <= 0.0 or not math.isfinite(width):
        return f"{value:.4g}"
    return f"{value:.{min(max(1 - math.floor(math.log10(width)), 0), 12)}f}"


def _table(result, robots: list[str]) -> Table:
    table = Table(title=f"Identified plant ({', '.join(robots)})", caption=f"95 % CI: {result.ci_method}")
    for col in ("parameter", "estimate", "95 % CI", "unit"):
        table.add_column(col, justify="left" if col == "parameter" else "right")
    for e in result.estimates.values():
        width = e.high - e.low
        if e.name == "command_delay_ticks":
            value, ci = f"{e.value:.0f}", f"[{e.low:.0f}, {e.high:.0f}]"
        else:
            value, ci = _shown(e.value, width), f"[{_shown(e.low, width)}, {_shown(e.high, width)}]"
        table.add_row(e.name, value + ("" if e.identifiable else " (not identified: kept)"), ci, e.unit)
    return table


def _write_yaml(path: Path, document: dict, header: str) -> None:
    import yaml

    try:
        path.write_text(header + yaml.safe_dump(document, sort_keys=False, allow_unicode=True))
    except OSError as exc:
        raise LabctlError(f"{path}: cannot write ({exc.strerror or exc})") from None


@app.command(epilog=examples("labctl identify sessions/SESSION", "labctl identify sessions/SESSION --profile-out lab-identified.yaml --json",
                                json_keys=f"{', '.join(IDENTIFY_KEYS)}; each of estimates: name, value, low, high, unit, identifiable."))
def identify(
    session: Annotated[str, typer.Argument(help="Session folder (of labctl sim or labctl run).")],
    out: Annotated[Path | None, typer.Option("--out", help=f"Where to write the plant section (default: SESSION/{PLANT_FILE}).")] = None,
    profile_out: Annotated[Path | None, typer.Option("--profile-out", help="Also write the session's profile with the identified plant (for labctl sim).")] = None,
    replicates: Annotated[int, typer.Option(help="Bootstrap replicates for the confidence intervals.", min=20, max=5000)] = 200,
    max_delay: Annotated[int, typer.Option(help="Largest command delay searched [ticks].", min=1, max=200)] = 8,
    as_json: JsonFlag = False,
) -> None:
    """Estimate the plant from a recorded session: motor lag τ [s], command delay [ticks], wheel-speed
    scale, measurement noise and slip, with 95 % confidence intervals, from the applied commands
    against the measured poses; writes a `plant:` section that labctl sim uses."""
    from labctl.identification.session import identified_profile, identify_session, plant_section

    try:
        plant_file = out or Path(session) / PLANT_FILE
        for option, target in (("--out", out), ("--profile-out", profile_out)):
            if target is not None:
                check_writable(option, target)
        profile, result, robots = identify_session(session, replicates=replicates, max_delay=max_delay)
        plant = plant_section(profile, result)
        plant_data = plant.model_dump(mode="json")
        header = f"# labctl identify {session}: the identified plant ({result.ci_method})\n"
        _write_yaml(plant_file, {"plant": plant_data}, header)
        profile_file = None
        if profile_out is not None:
            full = identified_profile(profile, plant)
            _write_yaml(profile_out, full.model_dump(mode="json"), header)
            profile_file = str(profile_out)
    except LabctlError as exc:
        raise fail_with(exc) from None
    human(as_json).print(_table(result, robots))
    delay = result.estimates["command_delay_ticks"]
    if delay.high > delay.low:
        lag = result.estimates["loop_lag_s"]
        err_console.print(
            f"note: delay and lag trade against each other in this session (delay CI [{delay.low:.0f}, {delay.high:.0f}] ticks); "
            f"their sum loop_lag_s = {lag.value * 1000:.1f} ms [{lag.low * 1000:.1f}, {lag.high * 1000:.1f}] is what it determines. "
            "A longer session, or one with sharper commands, separates them.", highlight=False)
    err_console.print(f"plant section → {plant_file}" + (f"; profile → {profile_file}" if profile_file else ""), highlight=False)
    if as_json:
        emit_json({
            "session": str(session),
            "robots": robots,
            "estimates": [vars(e) for e in result.estimates.values()],
            "ci_method": result.ci_method,
            "plant": plant_data,
            "plant_file": str(plant_file),
            "profile_file": profile_file,
        })
