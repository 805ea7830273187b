"""Log of a closed-loop run, one row per tick, and its compact on-disk form (.npz).

Arrays are indexed [tick, robot, ...] in the order of ``names`` (formation order, leader
first). Units: see each field.

Runs of any length: :class:`RunLogBuilder` keeps at most ``spill_bytes`` of rows in memory
and appends the rest to unlinked temporary files; the :class:`RunLog` of a spilled run maps
those files read-only (its arrays are views of the mapping). Consumers that go over the whole
run in :meth:`RunLog.blocks` (metrics, :meth:`RunLog.save_npz`, the divergence check) hold
one block at a time, and the pages of each block are released after it, so their memory
does not grow with the run's length.
"""

from __future__ import annotations

import json
import math
import mmap
import tempfile
import zipfile
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import BinaryIO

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
    maps: tuple[mmap.mmap, ...] = field(default=(), repr=False, compare=False)
    """Read-only mappings the arrays of a spilled run view (released block by block)."""

    ARRAYS = (
        "t", "pose_true", "pose_measured", "command", "u_raw", "measurement",
        "reference", "error", "z_hat", "disturbance", "status", "saturated",
    )

    def index(self, name: str) -> int:
        return self.names.index(name)

    BLOCK_TICKS = 1 << 12
    """Ticks per block of :meth:`blocks` for 3 robots (scaled by 3 / robots): ~2 MB of rows."""

    def blocks(self, ticks: int | None = None) -> Iterator["RunLog"]:
        """The run in consecutive blocks of ``ticks`` rows (views, not copies); the pages of a
        mapped run are released after each block, so going over a run holds one block."""
        n = len(self.t)
        step = max(1, int(ticks or max(1, self.BLOCK_TICKS * 3 // max(1, len(self.names)))))
        for i in range(0, n, step):
            yield replace(self, maps=(), **{k: getattr(self, k)[i:i + step] for k in self.ARRAYS})
            self.release()
        if not n:
            yield self

    def release(self) -> None:
        """Drop the resident pages of the mapped files (they are read again when touched)."""
        for m in self.maps:
            if hasattr(mmap, "MADV_DONTNEED") and len(m):
                m.madvise(mmap.MADV_DONTNEED)

    def _header(self) -> str:
        return json.dumps({
            "names": self.names,
            "leader_of": self.leader_of,
            "controller": self.controller,
            "tick_s": self.tick_s,
            "meta": self.meta,
        })

    def save_npz(self, path: Path) -> None:
        """Write the run as .npz (stored, not deflated: the noisy doubles deflate by ~15 % at
        ~30x the time), block by block (a spilled run never whole in memory)."""
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            with zf.open("header.npy", "w") as f:
                np.lib.format.write_array(f, np.asarray(self._header()))
            for key in self.ARRAYS:
                whole = getattr(self, key)
                with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array_header_2_0(f, {"descr": np.lib.format.dtype_to_descr(whole.dtype),
                                                             "fortran_order": False, "shape": whole.shape})
                    if not self.maps:
                        f.write(np.ascontiguousarray(whole).data)
                        continue
                    for block in self.blocks():
                        f.write(np.ascontiguousarray(getattr(block, key)).tobytes())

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


def _mapping(names: list[str], values):
    """Per-robot mapping of ``values`` (a mapping as it is; rows of an array in ``names`` order)."""
    if isinstance(values, np.ndarray):
        return dict(zip(names, values.tolist()))
    return values


def _pose_rows(names: list[str], poses) -> np.ndarray:
    """(n, 3) poses [m, m, rad] in ``names`` order (NaN for a robot absent) from an array, a
    :class:`~labctl.runtime.pose_gate_array.PoseArray` or the array tick's
    :class:`~labctl.runtime.tick_views.FreshPoses` over ``names`` (no Pose object per robot), or a mapping."""
    if isinstance(poses, np.ndarray):
        return poses
    xyt, present = getattr(poses, "xyt", None), getattr(poses, "present", None)
    if isinstance(xyt, np.ndarray) and list(poses.names) == names:
        return np.where(present[:, None], xyt, math.nan) if np.count_nonzero(present) < len(names) else xyt
    x, mask = getattr(poses, "x", None), getattr(poses, "mask", None)
    if isinstance(x, np.ndarray) and isinstance(mask, np.ndarray) and list(poses.names) == names:  # the array tick's FreshPoses
        rows = np.column_stack((x, poses.y, poses.theta))
        return rows if mask.all() else np.where(mask[:, None], rows, math.nan)
    nan3 = (math.nan, math.nan, math.nan)
    return np.array([tuple(poses.get(name, nan3))[:3] for name in names], dtype=float).reshape(len(names), 3)


class RunLogBuilder:
    """Collects ticks cheaply on the tick path, arrays at the end.

    Each robot's row is copied into one flat C array of doubles, so the tick's Python
    objects are freed at once instead of accumulating. Row layout per robot: pose_measured
    (3), pose_true (3), then the pairs in ``PAIRS`` order (2 each), status code, saturated.
    Once the rows in memory reach ``spill_bytes`` they are appended to unlinked temporary
    files (times, rows, status codes, saturation flags), so the memory of a run stays flat
    whatever its length; its disk use is ~176 bytes per robot-tick.
    """

    PAIRS = ("command", "u_raw", "measurement", "reference", "error", "z_hat", "disturbance")
    NAN_PAIR = (float("nan"), float("nan"))
    WIDTH = 3 + 3 + 2 * len(PAIRS) + 2
    SPILL_BYTES = 4 << 20

    def __init__(self, names: list[str], leader_of: dict[str, str | None], controller: str, tick_s: float,
                 spill_bytes: int | None = None):
        self.names = names
        self.leader_of = leader_of
        self.controller = controller
        self.tick_s = tick_s
        self.t = array("d")
        self.rows = array("d")
        self.spilled = 0
        self._spill_at = max(self.WIDTH * len(names), (spill_bytes or self.SPILL_BYTES) // 8)
        self._files: tuple[BinaryIO, ...] = ()
        self._array_names: object = None
        """The names sequence of the last array tick found to be in ``names`` order."""

    def record(self, out, measured, truth=None, disturbances=None) -> None:
        """Append one tick (a ControlTick TickOutput) with the measured and, if known, true poses.

        ``truth`` / ``disturbances``: mappings per robot, or (n, 3) / (n, 2) arrays in ``names``
        order. An array tick's output (its views over ``names``) is copied array by array, with
        no object per robot; the rows are the same, bit for bit."""
        if self._is_array_tick(out):
            self._record_arrays(out, measured, truth, disturbances)
        else:
            self._record_scalar(out, measured, _mapping(self.names, truth), _mapping(self.names, disturbances))
        if len(self.rows) >= self._spill_at:
            self._spill()

    def _is_array_tick(self, out) -> bool:
        names = getattr(out.results, "names", None)
        if names is None or getattr(out.results, "arrays", None) is None:
            return False
        if names is not self._array_names:
            if list(names) != self.names:
                return False
            self._array_names = names
        return True

    def _record_arrays(self, out, measured, truth, disturbances) -> None:
        """One tick of the array path: ``out.results.arrays`` and ``out.applied.v/w`` whole."""
        n = len(self.names)
        a = out.results.arrays
        table = np.full((n, self.WIDTH), math.nan)
        table[:, 0:3] = _pose_rows(self.names, measured)
        if truth is not None:
            table[:, 3:6] = _pose_rows(self.names, truth)
        applied = out.applied
        table[:, 6] = np.where(applied.mask, applied.v, math.nan)
        table[:, 7] = np.where(applied.mask, applied.w, math.nan)
        done = a.computed
        for col, values in zip(range(8, 18), (a.u0, a.u1, a.meas0, a.meas1, a.ref0, a.ref1, a.e0, a.e1, a.z0, a.z1)):
            table[done, col] = values[done]
        if disturbances is not None:
            d = np.asarray(disturbances, dtype=float) if isinstance(disturbances, np.ndarray) else \
                np.array([disturbances[name] for name in self.names], dtype=float)
            table[done, 18:20] = d[done]
        table[:, 20] = np.where(done, a.status, STATUS_CODES["no_data"])
        table[:, 21] = done & a.sat
        self.t.append(out.time_s)
        self.rows.frombytes(table.tobytes())

    def _record_scalar(self, out, measured, truth, disturbances) -> None:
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

    def _spill(self) -> None:
        """Append the rows in memory to the temporary files and start afresh."""
        if not self._files:
            self._files = tuple(tempfile.TemporaryFile(prefix=f"labctl-runlog-{k}-") for k in ("t", "rows", "st", "sat"))
        n = len(self.t)
        if not n:
            return
        table = np.frombuffer(self.rows, dtype=float).reshape(n, len(self.names), self.WIDTH)
        ft, frows, fst, fsat = self._files
        ft.write(memoryview(self.t).cast("B"))
        frows.write(memoryview(self.rows).cast("B"))
        fst.write(table[:, :, -2].astype(np.int8).tobytes())
        fsat.write(table[:, :, -1].astype(bool).tobytes())
        del table
        self.spilled += n
        self.t = array("d")
        self.rows = array("d")

    def __len__(self) -> int:
        return self.spilled + len(self.t)

    def build(self, meta: dict | None = None) -> RunLog:
        """The run's arrays: in memory for a short run, views of the mapped files for a spilled one."""
        if self._files:
            self._spill()
            return self._build_mapped(meta)
        n, r = len(self.t), len(self.names)
        table = np.frombuffer(self.rows, dtype=float).reshape(n, r, self.WIDTH) if n else np.zeros((0, r, self.WIDTH))
        return self._from_table(np.frombuffer(self.t, dtype=float).copy(), table, table[:, :, -2].astype(np.int8),
                                table[:, :, -1].astype(bool), meta, copy=True)

    def _build_mapped(self, meta: dict | None) -> RunLog:
        n, r = self.spilled, len(self.names)
        maps = []
        for f in self._files:
            f.flush()
            maps.append(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
        t = np.frombuffer(maps[0], dtype=float)
        table = np.frombuffer(maps[1], dtype=float).reshape(n, r, self.WIDTH)
        status = np.frombuffer(maps[2], dtype=np.int8).reshape(n, r)
        saturated = np.frombuffer(maps[3], dtype=bool).reshape(n, r)
        log = self._from_table(t, table, status, saturated, meta, copy=False)
        log.maps = tuple(maps)
        return log

    def _from_table(self, t, table, status, saturated, meta, copy: bool) -> RunLog:
        def cut(a: np.ndarray) -> np.ndarray:
            return a.copy() if copy else a

        pairs = {key: cut(table[:, :, 6 + 2 * i : 8 + 2 * i]) for i, key in enumerate(self.PAIRS)}
        return RunLog(
            names=self.names,
            leader_of=self.leader_of,
            controller=self.controller,
            tick_s=self.tick_s,
            t=t,
            pose_measured=cut(table[:, :, 0:3]),
            pose_true=cut(table[:, :, 3:6]),
            status=status,
            saturated=saturated,
            meta=dict(meta or {}),
            **pairs,
        )
