"""What every command shares: the Typer app and its root options, consoles, exit codes, profile
resolution and overrides, error reporting (one message, no traceback) and the metrics tables.

Heavy modules (numpy, pydantic models, the simulator) are imported inside the functions that use
them, so that ``labctl --help`` and argument errors stay fast."""

from __future__ import annotations

import logging
import math
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from labctl import settings
from labctl.cli.conventions import LabctlTyper, LogLevel, configure_logging, errors_only, examples, log_level
from labctl.errors import LabctlError, ProfileError
from labctl.runtime.keepawake import KeepAwakeMode
from labctl.suggest import did_you_mean

log = logging.getLogger("labctl.cli")

if TYPE_CHECKING:
    from labctl.metrics import RobotMetrics
    from labctl.profile import Profile
    from labctl.runlog import RunLog

ENVIRONMENT_HELP = "Environment (a command-line option wins):\n\n" + "\n".join(
    f"  {name}: {text}" for name, text in settings.DOCUMENTED.items()
)

app = LabctlTyper(
    no_args_is_help=True, help="Real-time lab control for formations of differential-drive robots.",
    epilog=examples("labctl sim paper-exp1-adrc --figures", "labctl run --help") + "\n\n" + ENVIRONMENT_HELP,
)
profile_app = LabctlTyper(no_args_is_help=True, help="Profile utilities.")
app.add_typer(profile_app, name="profile")

DEFAULT_PROFILE = "paper-exp1-adrc"
"""What ``labctl sim`` runs without a profile (``labctl run`` needs one)."""
EXIT_DIVERGED = 1
EXIT_BAD_INPUT = 2
EXIT_INCOMPLETE = 5
"""labctl replay: the readable part of a cut log reproduces, the rest could not be verified."""

console = Console()
if not console.is_terminal:
    console = Console(width=200)
err_console = Console(stderr=True, soft_wrap=True)

JsonFlag = Annotated[bool, typer.Option("--json", help="One JSON document on stdout (keys in --help); human text goes to stderr.")]


def sessions_option(text: str):
    """The ``--out`` / sessions-folder option (default ``LABCTL_SESSIONS``, else ``sessions``)."""
    return typer.Option("--out", envvar=settings.SESSIONS, help=text)


def human(as_json: bool) -> Console:
    """Where tables and other human text go: stderr when stdout carries the JSON document."""
    return err_console if as_json else console


def _version(value: bool) -> None:
    if value:
        from labctl import __version__

        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the labctl version and exit.")] = False,
    level: Annotated[LogLevel, typer.Option("--log-level", envvar=settings.LOG_LEVEL, case_sensitive=False,
                                            help="Log level of labctl and its drivers (on stderr).")] = LogLevel.warning,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, show_default=False, help="More log output (-v info, -vv debug).")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Errors only: no progress bars, no log below error.")] = False,
) -> None:
    """Real-time lab control for formations of differential-drive robots."""
    configure_logging(log_level(level, verbose, quiet))


def bundled_profiles() -> dict[str, Path]:
    """Built-in profiles shipped in ``labctl.profiles`` (the repository's ``profiles/``)."""
    root = resources.files("labctl.profiles")
    return {Path(p.name).stem: Path(str(p)) for p in root.iterdir() if p.name.endswith((".yaml", ".yml"))}


def known_profiles() -> dict[str, Path]:
    """Profiles by name: the folders of ``LABCTL_PROFILE_PATH`` (first wins), then the built-in ones."""
    found: dict[str, Path] = {}
    for folder in settings.profile_folders():
        try:
            entries = sorted(folder.iterdir())
        except OSError:
            continue  # a folder on the path that is not there: nothing from it
        for path in entries:
            if path.suffix in (".yaml", ".yml"):
                found.setdefault(path.stem, path)
    for name, path in bundled_profiles().items():
        found.setdefault(name, path)
    return found


def resolve_profile(ref: str) -> Profile:
    """A profile from a file path or a profile name (``LABCTL_PROFILE_PATH``, then built-in)."""
    from labctl.profile import load_profile

    path = Path(ref)
    try:
        exists = path.exists()
    except (OSError, ValueError) as exc:
        raise ProfileError(f"profile {ref[:80]!r}: not a usable path ({getattr(exc, 'strerror', None) or exc})") from None
    if path.suffix in (".yaml", ".yml") or exists:
        log.debug("profile %r: the file %s", ref, path)
        return load_profile(path)
    known = known_profiles()
    if ref in known:
        log.debug("profile %r: %s", ref, known[ref])
        return load_profile(known[ref])
    raise ProfileError(
        f"profile {ref[:80]!r}: no such file and no profile of that name{did_you_mean(ref, known)} "
        f"(profiles: {', '.join(sorted(known))})"
    )


def fail_with(exc: LabctlError) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {escape(str(exc))}", markup=True, highlight=False)
    return typer.Exit(EXIT_BAD_INPUT)


def check_writable(option: str, target: Path) -> None:
    """Fail now, before long work, when ``target``'s folder does not take a new file (a temporary
    file is made and removed there: permission bits alone miss read-only and virtual file systems)."""
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=target.parent, prefix=".labctl-write-check-"):
            pass
    except OSError as exc:
        raise LabctlError(f"{option} {target}: cannot write into {target.parent} ({exc.strerror or exc})") from None


def check_file_writable(option: str, target: Path) -> None:
    """:func:`check_writable` for an output file whose folder the command makes: that folder is
    made now (with its parents), as it would be later; one line naming the option otherwise."""
    folder = target.parent
    try:
        if target.is_dir():
            raise LabctlError(f"{option} {target}: a folder, expected a file")
        if folder.exists() and not folder.is_dir():
            raise LabctlError(f"{option} {target}: {folder} is not a folder")
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LabctlError(f"{option} {target}: cannot make the folder {folder} ({exc.strerror or exc})") from None
    check_writable(option, target)


def rerun_target(text: str):
    """``--rerun TEXT`` parsed (:func:`labctl.session.playback.parse_target`), its ``.rrd`` (save:
    PATH, or the file beside a viewer) checked writable now, before any work."""
    from labctl.session.playback import parse_target

    target = parse_target(text)
    if target.path is not None:
        check_file_writable("--rerun", target.path)
    return target


def with_overrides(profile: Profile, duration: float | None, seed: int | None, controller: str | None) -> Profile:
    from labctl.profile import parse_profile

    update = {}
    if duration is not None:
        update["duration_s"] = duration
    if seed is not None:
        update["seed"] = seed
    if controller is not None:
        update["controller"] = controller
    if not update:
        return profile
    return parse_profile({**profile.model_dump(mode="json"), **update}, f"{profile.name} (with command-line overrides)")


def fmt_value(v: float | None, scale: float = 1.0) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    return f"{v * scale:.2f}"


def metrics_table(title: str, rows: list[tuple[str, list[RobotMetrics]]]) -> Table:
    """One row per (run, robot, signal): RMS and max per window (as far as each run covers it:
    runs of different lengths get their own columns, "—" where a run has no such window),
    settling per reference segment."""
    from labctl.metrics import window_label

    table = Table(title=title, header_style="bold")
    keys: list[str] = []
    for _, robots in rows:
        for rm in robots:
            for sig in rm.signals:
                keys.extend(k for k in sig.rms if k not in keys)
    table.add_column("run")
    table.add_column("robot")
    table.add_column("error")
    for key in keys:
        table.add_column(f"RMS {window_label(key)}", justify="right")
    for key in keys:
        table.add_column(f"max {window_label(key)}", justify="right")
    table.add_column(escape("settling [s] per segment"), justify="right")
    for run, robots in rows:
        for rm in robots:
            label = rm.robot if rm.leader is None else f"{rm.robot}→{rm.leader}"
            for sig in rm.signals:
                scale, unit = (1000.0, "mm") if sig.unit == "m" else (1000.0, "mrad")
                settle = ", ".join(fmt_value(v) for v in sig.settling_s.values())
                table.add_row(
                    run,
                    label,
                    escape(f"{sig.signal} [{unit}]"),
                    *[fmt_value(sig.rms.get(k), scale) for k in keys],
                    *[fmt_value(sig.max_abs.get(k), scale) for k in keys],
                    settle,
                )
    return table


def effort_table(title: str, rows: list[tuple[str, dict[str, dict[str, float]]]]) -> Table:
    """One row per (run, robot): the applied command's effort (labctl.metrics.command_effort) and,
    from the second run on, its effort ratio against the first run's same robot."""
    from labctl.metrics import effort_ratio

    table = Table(title=title, header_style="bold")
    for column in ("run", "robot"):
        table.add_column(column)
    for column in ("ω RMS [rad/s]", "Δv RMS per tick [mm/s]", "Δω RMS per tick [mrad/s]", "effort vs first run"):
        table.add_column(escape(column), justify="right")
    base = rows[0][1] if rows else {}
    for index, (run, effort) in enumerate(rows):
        for robot, figures in effort.items():
            ratio = effort_ratio(figures, base[robot])["effort"] if index and robot in base else None
            table.add_row(run, robot, fmt_value(figures["omega_rms"]), fmt_value(figures["dv_rms"], 1000.0),
                          fmt_value(figures["domega_rms"], 1000.0), "—" if ratio is None else f"×{ratio:.2f}")
    return table


def progress_bar(label: str, quiet: bool) -> Progress:
    """A progress bar on stderr; off with ``-q`` (the command's or labctl's) and when stderr is not a terminal."""
    return Progress(
        TextColumn(f"[bold]{escape(label)}[/]"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
        TimeRemainingColumn(), console=err_console, transient=True,
        disable=quiet or errors_only() or not err_console.is_terminal,
    )



def write_figures_progress(runs: list, out_dir: Path, profiles: list, quiet: bool) -> list[Path]:
    """:func:`labctl.figures.write_figures` with a progress indicator on stderr (see :func:`progress_bar`)."""
    from labctl.figures import write_figures

    with progress_bar("figures", quiet) as bar:
        bar.add_task("figures", total=None)  # one call: a pulsing bar while it draws and saves
        return write_figures(runs, out_dir, profiles=profiles)


def metrics_brief(metrics: list[RobotMetrics]) -> dict:
    """RMS per robot and signal over the first window, for session listings."""
    brief = {}
    for rm in metrics:
        for sig in rm.signals:
            first = next(iter(sig.rms.values()), math.nan)  # no window within the run: nan
            brief[f"{rm.robot}.{sig.signal}_rms"] = first
    return brief



def tick_table(stats) -> Table:
    table = Table(title="Tick timing", header_style="bold")
    for col in ("ticks", "missed", "late > 1 ms", "lateness median [µs]", "p99 [µs]", "max [µs]", "compute median [µs]", "p99 [µs] "):
        table.add_column(escape(col), justify="right")
    table.add_row(
        str(stats.ticks), str(stats.missed), str(stats.late_over_threshold),
        f"{stats.lateness_median_s * 1e6:.0f}", f"{stats.lateness_p99_s * 1e6:.0f}", f"{stats.lateness_max_s * 1e6:.0f}",
        f"{stats.compute_median_s * 1e6:.0f}", f"{stats.compute_p99_s * 1e6:.0f}",
    )
    return table



def keep_awake(mode: KeepAwakeMode, virtual: bool):
    """Start the keep-awake spinner (and pin the tick thread) if ``mode`` asks for it on this machine."""
    from labctl.runtime.keepawake import start_if_wanted

    awake = None if virtual else start_if_wanted(mode)
    if awake is None:
        return None
    err_console.print(f"tick pinned to CPU {awake.cpus[0]}, kept awake by a SCHED_IDLE spinner (--keep-cpu-awake {mode.value}; see --help)")
    return awake



def apply_sets(profile: Profile, sets: list[str], controller: str | None) -> Profile:
    """Profile with ``key.path=value`` overrides (values in YAML, list items by index, e.g.
    ``robots.1.formation.0.d=0.3``) and optionally another controller; validated like a file."""
    from labctl.profile import parse_profile
    from labctl.profile_loading import load_yaml_text

    data = profile.model_dump(mode="json")
    for item in sets:
        shown = repr(item if len(item) <= 80 else item[:77] + "...")
        if "=" not in item:
            raise ProfileError(f"--set {shown}: expected key.path=value, e.g. follower_gains.wbar=[2,2]")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node: object = data
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            if isinstance(node, dict) and (part in node or (last and part)):
                slot: object = part
            elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
                slot = int(part)
            else:
                hint = did_you_mean(part, node) if isinstance(node, dict) else ""
                raise ProfileError(f"--set {shown}: the profile has no field {'.'.join(parts[: depth + 1])!r}{hint}")
            if not last:
                node = node[slot]  # type: ignore[index]
        node[slot] = load_yaml_text(raw, f"--set {key.strip()}")  # type: ignore[index]
    if controller is not None:
        data["controller"] = controller
    data["name"] = f"{profile.name[:56]}-what-if"
    return parse_profile(data, "what-if profile (--set/--controller)")


AllowUncertified = Annotated[bool, typer.Option(
    "--allow-uncertified",
    help="Start even when the loop certificate (labctl check) fails: warned, and recorded in session.json.")]


def certificate_gate(profile: Profile, allow_uncertified: bool) -> dict:
    """The loop certificate (labctl.stability) before anything starts: raises
    :class:`labctl.stability.UncertifiedLoopError` (exit 2) for an unstable or below-margin loop,
    unless ``allow_uncertified`` (then one warning on stderr). Returns what session.json records."""
    from labctl.stability import UncertifiedLoopError, certify_profile

    cert = certify_profile(profile)
    refusal = cert.refusal()
    if refusal is not None and not allow_uncertified:
        raise UncertifiedLoopError(
            f"{refusal} (labctl check shows every loop; --allow-uncertified starts it anyway)"
        )
    if refusal is not None:
        err_console.print(f"[bold yellow]WARNING:[/] {escape(refusal)} (started with --allow-uncertified)", highlight=False)
    return {**cert.record(), "allowed_uncertified": refusal is not None}
