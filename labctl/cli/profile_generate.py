"""``labctl profile generate chain|tree|grid``: a large-formation profile (labctl.formations) as YAML."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from labctl.cli.common import JsonFlag, err_console, fail_with, profile_app
from labctl.cli.conventions import emit_json, examples
from labctl.errors import LabctlError


@profile_app.command("generate", epilog=examples(
    "labctl profile generate chain --robots 100 --out chain100.yaml",
    "labctl profile generate tree --robots 60 --branching 3 --path lemniscate",
    "labctl profile generate grid --robots 49 --columns 8 --json > grid49.json",
    json_keys="the profile's own fields (labctl profile schema)."))
def profile_generate(
    shape: Annotated[str, typer.Argument(help="Formation: chain, tree or grid (followers in rows behind the leader).")],
    robots: Annotated[int, typer.Option("--robots", "-n", help="Robots, the leader included.")] = 10,
    spacing: Annotated[float, typer.Option(help="Distance between neighbours in the formation [m].")] = 0.3,
    branching: Annotated[int, typer.Option(help="Children per robot (tree).")] = 2,
    columns: Annotated[int, typer.Option(help="Followers per row (grid; 0: about the square root of N).")] = 0,
    path: Annotated[str, typer.Option(help="The leader's reference: circle or lemniscate (sized to the formation).")] = "circle",
    duration: Annotated[float, typer.Option(help="Run length duration_s [s].")] = 30.0,
    seed: Annotated[int, typer.Option(help="Noise seed.")] = 0,
    controller: Annotated[str, typer.Option(help="adrc or pi.")] = "adrc",
    name: Annotated[Optional[str], typer.Option(help="Profile name (default: SHAPE-N).")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Write the YAML here (default: stdout).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Generate a valid profile of N robots in a chain, tree or grid, the leader on a circle or figure-eight."""
    import yaml

    from labctl.formations import FormationRequest, generate_profile
    from labctl.profile import parse_profile

    try:
        if controller not in ("adrc", "pi"):
            raise LabctlError(f"--controller {controller!r}: expected adrc or pi")
        req = FormationRequest(shape, robots, spacing, branching, columns, path, duration, seed=seed,  # type: ignore[arg-type]
                               controller=controller, name=name)  # type: ignore[arg-type]
        data = generate_profile(req)
        parse_profile(data, f"generated {shape}-{robots}")  # holds the profile's own checks
    except LabctlError as exc:
        raise fail_with(exc) from None
    text = f"# labctl profile generate {shape} --robots {robots}\n" + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    if out is not None:
        try:
            out.write_text(text)
        except OSError as exc:
            raise fail_with(LabctlError(f"--out {out}: cannot write: {exc.strerror or exc}")) from None
        err_console.print(f"{data['name']}: {robots} robots ({shape}) → {out}")
    if as_json:
        emit_json(json.loads(json.dumps(data)))
    elif out is None:
        sys.stdout.write(text)
