"""Where a Rerun stream goes: a spawned viewer, a running viewer, a gRPC server, a file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, model_validator

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"


class RerunTarget(BaseModel):
    """Where the Rerun stream goes.

    mode: ``spawn`` a local viewer (listening on ``port``); ``connect`` to a running viewer at
    ``url``; ``serve`` gRPC on ``host:port`` for a remote viewer (``rerun rerun+http://HOST:PORT/proxy``;
    ``host`` 127.0.0.1 by default: Rerun's server has no authentication, so beyond loopback is
    the caller's explicit choice, see :func:`labctl.security.rerun_problem`); ``save`` only an
    ``.rrd`` at ``path``. With the other modes, ``path`` also saves the ``.rrd``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["spawn", "connect", "serve", "save"] = "save"
    url: str = DEFAULT_URL
    host: str = "127.0.0.1"
    port: int = Field(default=9876, ge=1, le=65535)
    path: Optional[Path] = None
    server_memory_limit: str = "1GiB"

    @model_validator(mode="after")
    def _check(self) -> "RerunTarget":
        if self.mode == "save" and self.path is None:
            raise ValueError("rerun target mode 'save' needs a path, e.g. path: run.rrd")
        if self.mode == "connect" and not self.url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ValueError(
                f"rerun target url = {self.url!r}: expected rerun://, rerun+http:// or rerun+https://, "
                f"e.g. {DEFAULT_URL}"
            )
        return self

    def describe(self) -> str:
        where = {
            "spawn": f"native viewer (spawned) on port {self.port}",
            "connect": f"viewer at {self.url}",
            "serve": f"gRPC server on {self.host}:{self.port}",
            "save": f"{self.path}",
        }[self.mode]
        if self.mode != "save" and self.path is not None:
            where += f" + {self.path}"
        return where

