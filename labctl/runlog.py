"""In-memory log of a closed-loop run, one row per tick, and its compact on-disk form (.npz).

Arrays are indexed [tick, robot, ...] in the order of ``names`` (formation order, leader
first). Units: see each field.
"""

from __future__ import annotations

import json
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
    """Collects ticks into flat Python lists (cheap appends on the tick path), arrays at the end."""

    PAIRS = ("command", "u_raw", "measurement", "reference", "error", "z_hat", "disturbance")
    NAN_PAIR = (float("nan"), float("nan"))

    def __init__(self, names: list[str], leader_of: dict[str, str | None], controller: str, tick_s: float):
        self.names = names
        self.leader_of = leader_of
        self.controller = controller
        self.tick_s = tick_s
        self.t: list[float] = []
        self.pose_true: list[float] = []
        self.pose_measured: list[float] = []
        self.status: list[int] = []
        self.saturated: list[bool] = []
        self.pairs: dict[str, list[float]] = {k: [] for k in self.PAIRS}

    def record(self, out, measured, truth=None, disturbances=None) -> None:
        """Append one tick (a ControlTick TickOutput) with the measured and, if known, true poses."""
        self.t.append(out.time_s)
        nan = self.NAN_PAIR
        pairs = self.pairs
        command, u_raw, meas, ref = pairs["command"], pairs["u_raw"], pairs["measurement"], pairs["reference"]
        error, z_hat, dist = pairs["error"], pairs["z_hat"], pairs["disturbance"]
        nan3 = (nan[0], nan[0], nan[0])
        results, applied = out.results, out.applied
        pose_measured, pose_true = self.pose_measured, self.pose_true
        status, saturated = self.status, self.saturated
        for name in self.names:
            pose_measured.extend(measured.get(name, nan3))
            pose_true.extend(truth[name] if truth is not None else nan3)
            res = results.get(name)
            if res is None:
                for key in self.PAIRS:
                    pairs[key].extend(nan)
                command[-2:] = applied.get(name, nan)
                status.append(STATUS_CODES["no_data"])
                saturated.append(False)
                continue
            o = res.output
            command.extend(applied.get(name, nan))
            u_raw.extend(o.u)
            meas.extend(res.measurement)
            ref.extend(o.reference)
            error.extend(o.e)
            z_hat.extend(o.z_hat)
            dist.extend(disturbances[name] if disturbances is not None else nan)
            status.append(STATUS_CODES[o.status])
            saturated.append(res.saturated)

    def __len__(self) -> int:
        return len(self.t)

    def build(self, meta: dict | None = None) -> RunLog:
        n, r = len(self.t), len(self.names)
        return RunLog(
            names=self.names,
            leader_of=self.leader_of,
            controller=self.controller,
            tick_s=self.tick_s,
            t=np.array(self.t, dtype=float),
            pose_true=np.array(self.pose_true, dtype=float).reshape(n, r, 3),
            pose_measured=np.array(self.pose_measured, dtype=float).reshape(n, r, 3),
            status=np.array(self.status, dtype=np.int8).reshape(n, r),
            saturated=np.array(self.saturated, dtype=bool).reshape(n, r),
            meta=dict(meta or {}),
            **{k: np.array(v, dtype=float).reshape(n, r, 2) for k, v in self.pairs.items()},
        )
