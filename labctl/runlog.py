"""In-memory log of a closed-loop run, one row per tick, and its compact on-disk form (.npz).

Arrays are indexed [tick, robot, ...] in the order of ``names`` (formation order, leader
first). Units: see each field.
"""

from __future__ import annotations

import json
import math
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

STATUS_CODES = {"ok": 0, "out_of_view": 1, "singular": 2, "no_data": 3}


@dataclass
class RunLog:
    """Time series of a run.

    t [s]; pose_true / pose_measured [m, m, rad]; command (applied) and u_raw (before
    saturation) (v [m/s], ω [rad/s]); measurement (leader: χ [m]; follower: d [m], α [rad]);
    reference (leader: χ* [m]; follower: d* [m], α* [rad]); error = measurement − reference
    (angles wrapped); z_hat: disturbance estimate Φ̂ per channel; disturbance: true slip/slope
    φ [m/s; world frame]; status: STATUS_CODES; saturated: wheel limit active.
    """

    names: list[str]
    leader_of: dict[str, str | None]
    controller: str
    tick_s: float
    t: np.ndarray
    pose_true: np.ndarray
    pose_measured: np.ndarray
    command: np.ndarray
    u_raw: np.ndarray
    measurement: np.ndarray
    reference: np.ndarray
    error: np.ndarray
    z_hat: np.ndarray
    disturbance: np.ndarray
    status: np.ndarray
    saturated: np.ndarray
    meta: dict = field(default_factory=dict)

    ARRAYS = (
        "t", "pose_true", "pose_measured", "command", "u_raw", "measurement",
        "reference", "error", "z_hat", "disturbance", "status", "saturated",
    )

    def index(self, name: str) -> int:
        return self.names.index(name)

    def save_npz(self, path: Path) -> None:
        header = {
            "names": self.names,
            "leader_of": self.leader_of,
            "controller": self.controller,
            "tick_s": self.tick_s,
            "meta": self.meta,
        }
        np.savez_compressed(path, header=json.dumps(header), **{k: getattr(self, k) for k in self.ARRAYS})

    @classmethod
    def load_npz(cls, path: Path) -> "RunLog":
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            arrays = {k: data[k] for k in cls.ARRAYS}
        return cls(
            names=header["names"],
            leader_of=header["leader_of"],
            controller=header["controller"],
            tick_s=header["tick_s"],
            meta=header.get("meta", {}),
            **arrays,
        )


class RunLogBuilder:
    """Collects ticks cheaply on the tick path, arrays at the end.

    Each robot's row is copied into one flat C array of doubles, so the tick's Python
    objects are freed at once instead of accumulating (the run's memory stays flat).
    Row layout per robot: pose_measured (3), pose_true (3), then the pairs in ``PAIRS`` order
    (2 each), status code, saturated.
    """

    PAIRS = ("command", "u_raw", "measurement", "reference", "error", "z_hat", "disturbance")
    NAN_PAIR = (float("nan"), float("nan"))
    WIDTH = 3 + 3 + 2 * len(PAIRS) + 2

    def __init__(self, names: list[str], leader_of: dict[str, str | None], controller: str, tick_s: float):
        self.names = names
        self.leader_of = leader_of
        self.controller = controller
        self.tick_s = tick_s
        self.t = array("d")
        self.rows = array("d")

    def record(self, out, measured, truth=None, disturbances=None) -> None:
        """Append one tick (a ControlTick TickOutput) with the measured and, if known, true poses."""
        self.t.append(out.time_s)
        nan = math.nan
        nan3 = (nan, nan, nan)
        no_data = STATUS_CODES["no_data"]
        results, applied = out.results, out.applied
        append = self.rows.extend
        for name in self.names:
            pm = measured.get(name, nan3)
            pt = truth[name] if truth is not None else nan3
            res = results.get(name)
            cmd = applied.get(name, (nan, nan))
            if res is None:
                append((pm[0], pm[1], pm[2], pt[0], pt[1], pt[2], cmd[0], cmd[1],
                        nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, no_data, False))
                continue
            o = res.output
            m, u, r, e, z = res.measurement, o.u, o.reference, o.e, o.z_hat
            d = disturbances[name] if disturbances is not None else (nan, nan)
            append((pm[0], pm[1], pm[2], pt[0], pt[1], pt[2], cmd[0], cmd[1], u[0], u[1], m[0], m[1],
                    r[0], r[1], e[0], e[1], z[0], z[1], d[0], d[1], STATUS_CODES[o.status], res.saturated))

    def __len__(self) -> int:
        return len(self.t)

    def build(self, meta: dict | None = None) -> RunLog:
        n, r = len(self.t), len(self.names)
        table = np.frombuffer(self.rows, dtype=float).reshape(n, r, self.WIDTH) if n else np.zeros((0, r, self.WIDTH))
        pairs = {key: table[:, :, 6 + 2 * i : 8 + 2 * i].copy() for i, key in enumerate(self.PAIRS)}
        return RunLog(
            names=self.names,
            leader_of=self.leader_of,
            controller=self.controller,
            tick_s=self.tick_s,
            t=np.frombuffer(self.t, dtype=float).copy(),
            pose_measured=table[:, :, 0:3].copy(),
            pose_true=table[:, :, 3:6].copy(),
            status=table[:, :, -2].astype(np.int8),
            saturated=table[:, :, -1].astype(bool),
            meta=dict(meta or {}),
            **pairs,
        )
