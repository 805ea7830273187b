"""``labctl merge SUPERVISOR AGENT…``: the agents' own sessions merged into their supervisor's."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from labctl.cli.common import JsonFlag, app, err_console, fail_with
from labctl.cli.conventions import emit_json, examples
from labctl.errors import LabctlError

MERGE_KEYS = ("supervisor", "out", "agents", "blind_spans")


@app.command(epilog=examples("labctl merge sessions/SUP sessions/AGENT-R3 sessions/AGENT-R2 sessions/AGENT-R1",
                             json_keys=", ".join(MERGE_KEYS)))
def merge(
    supervisor: Annotated[Path, typer.Argument(help="The supervisor's session (labctl run with agents).")],
    agents: Annotated[list[Path], typer.Argument(help="The agents' own sessions (labctl agent), copied from their hosts.")],
    as_json: JsonFlag = False,
) -> None:
    """Merge the agents' own sessions into their supervisor's: where the supervisor could not see an
    agent (a cut link, a frozen host) it recorded that agent's last report; the agent recorded what it
    did. Writes agents_merged.json in the supervisor's folder (read by labctl.session.agents_merge.read_merged)
    and lists those spans."""
    from labctl.session.agents_merge import write_merge

    try:
        out, spans = write_merge(supervisor, agents)
    except LabctlError as exc:
        raise fail_with(exc) from None
    for s in spans:
        did = ", ".join(f"{k} ×{n}" for k, n in {**s.agent_stops, **s.agent_events}.items()) or "no stop"
        err_console.print(escape(f"{s.robot}: supervisor blind {s.t0:.2f}–{s.t1:.2f} s (ticks {s.first_tick}–{s.last_tick}); "
                                 f"the agent moved it {s.agent_moving_ticks} ticks; {did}"), highlight=False)
    err_console.print(escape(f"merged {len(agents)} agent session(s): {len(spans)} blind span(s); {out}"), highlight=False)
    if as_json:
        emit_json({"supervisor": str(supervisor), "out": str(out), "agents": [str(a) for a in agents],
                   "blind_spans": [asdict(s) for s in spans]})
