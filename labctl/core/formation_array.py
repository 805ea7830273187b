"""The formation controller over arrays of robots: the laws of :mod:`labctl.core.control`, vectorised.

Same equations as :class:`labctl.core.formation.FormationController` (the scalar path), written
over numpy arrays indexed by the graph's order (index 0 is the leader): follower ADRC (eqs.
14, 16) with the GPIO of eq. (11) for any number of extended states, follower PI (section
4.1), the reference-step shift of the observer, the Proposition 1 singular guard, the
out-of-view rule of :func:`labctl.core.kinematics.leader_in_view`, wheel saturation, and the
update with the applied command. The single leader runs its scalar law (one robot: an array
would only add overhead). Every operation is done in the scalar code's order, so results
agree bit for bit except where numpy's ``arctan2``/``hypot`` round differently from
``math.atan2``/``math.hypot`` (one ulp of η; the tests bound commands to 1e-12).

No per-robot Python object is made on the hot path: state is preallocated arrays; each
tick's outputs are fresh arrays (a snapshot the caller may keep). Robots without a
measurement compute NaN/inf in their rows, never used: callers run the array tick under
``np.errstate(all="ignore")`` (``ControlTick`` does).
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from labctl.core.control import (
    MIN_PAIR_DISTANCE_M,
    STATUS_OK,
    STATUS_OUT_OF_VIEW,
    STATUS_SINGULAR,
    FollowerADRC,
    FollowerPI,
    LeaderADRC,
    LeaderPI,
)
from labctl.core.formation import FormationController, RobotResult
from labctl.core.kinematics import TWO_PI, Pose

STATUS_CODES = (STATUS_OK, STATUS_OUT_OF_VIEW, STATUS_SINGULAR)
"""Status of a robot's output by code: 0 ok, 1 out of view, 2 singular."""
OK, OUT_OF_VIEW, SINGULAR = 0, 1, 2

_ADRC_ATTRS = frozenset({"h", "channels", "k", "_flat", "l", "singular_margin", "view_margin_rad", "saturation_aware"})
_PI_ATTRS = frozenset({"h", "kp", "ki", "l", "singular_margin", "view_margin_rad"})


def array_unsupported(controller: FormationController) -> str | None:
    """Why the array path cannot run this controller (None: it can).

    Explicit: a law with any attribute (option) this module does not implement falls back to
    the scalar path, as do mixed follower laws; ``saturation_aware`` is implemented.
    """
    leader = controller.leader_law
    if type(leader) not in (LeaderADRC, LeaderPI):
        return f"leader law {type(leader).__name__} has no array form"
    laws = [controller.follower_laws[n] for n in controller.graph.followers()]
    if not laws:
        return "no followers"
    kinds = {type(law) for law in laws}
    if len(kinds) != 1 or not kinds <= {FollowerADRC, FollowerPI}:
        return f"follower laws {sorted(k.__name__ for k in kinds)}: the array path needs one law type, ADRC or PI"
    known = _ADRC_ATTRS if FollowerADRC in kinds else _PI_ATTRS
    first = laws[0]
    extra = set(vars(first)) - known
    if extra:
        return f"follower law options {sorted(extra)} have no array form"
    signature = _law_signature(first)
    for law in laws[1:]:
        if set(vars(law)) != set(vars(first)) or _law_signature(law) != signature:
            return "follower laws with different parameters"
    return None


def _law_signature(law: FollowerADRC | FollowerPI) -> tuple:
    if isinstance(law, FollowerADRC):
        gains = tuple((ch.ad, ch.bd) for ch in law.channels)
        return (law.h, law.k, gains, law.l, law.singular_margin, law.view_margin_rad, law.saturation_aware)
    return (law.h, law.kp, law.ki, law.l, law.singular_margin, law.view_margin_rad)


def any_of(mask: np.ndarray) -> bool:
    """mask.any() for a boolean array, without ndarray.any's Python-level wrapper (~10x quicker)."""
    return np.count_nonzero(mask) != 0


def all_of(mask: np.ndarray) -> bool:
    """mask.all() for a boolean array, the quick way (see ``any_of``)."""
    return np.count_nonzero(mask) == mask.size


def wrap_array(a: np.ndarray) -> np.ndarray:
    """kinematics.wrap_angle over an array: (a + π) mod 2π − π [rad], bit for bit.

    Python's float ``%`` is C ``fmod`` (exact), plus 2π where the remainder is negative and +0.0
    for a zero remainder; written out (and skipped when every value is in range) it costs a
    fraction of ``np.mod``."""
    m = a + math.pi
    if all_of((m >= 0.0) & (m < TWO_PI)):
        return m - math.pi  # already in [0, 2π): fmod leaves it as it is
    m = np.fmod(m, TWO_PI)
    m[m < 0.0] += TWO_PI
    m[m == 0.0] = 0.0
    return m - math.pi


_wrap = wrap_array


class ScheduleTable:
    """Every follower's η*(τ) = (d* [m], α* [rad]) as arrays, looked up once per segment boundary.

    The union of all schedules' start times splits τ into intervals on which every
    schedule is constant; each interval's arrays are built on first use from the scalar
    ``FormationSchedule.reference`` (the one rule) and kept.
    """

    def __init__(self, n: int, schedules: dict[int, object]) -> None:
        self.n = n
        self.schedules = schedules
        self.starts = sorted({s for sched in schedules.values() for s in sched.starts})  # type: ignore[attr-defined]
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def at(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        j = bisect.bisect_right(self.starts, tau) - 1
        hit = self._cache.get(j)
        if hit is None:
            probe = self.starts[j] if j >= 0 else -math.inf
            d = np.zeros(self.n)
            a = np.zeros(self.n)
            for i, sched in self.schedules.items():
                ref = sched.reference(probe)  # type: ignore[attr-defined]
                d[i], a[i] = ref.d, ref.alpha
            hit = self._cache[j] = (d, a)
        return hit


class FormationArrays:
    """One tick's controller output over all robots (arrays of length N, graph order).

    computed: robots with an output this tick; u0, u1: raw command (v [m/s], ω [rad/s]);
    e0, e1: tracking error; z0, z1: Φ̂ (PI: the integral term); status: codes of
    :data:`STATUS_CODES`; m11 … m22: the input matrix M of ė = M u + Φ; ref0, ref1: set-point;
    cmd0, cmd1: saturated command; sat: saturated; meas0, meas1: measurement (leader χ [m],
    follower (d [m], α [rad])). ``leader``: the leader's scalar result, or None.
    """

    __slots__ = (
        "cmd0", "cmd1", "computed", "e0", "e1", "leader", "m11", "m12", "m21", "m22",
        "meas0", "meas1", "ref0", "ref1", "sat", "status", "u0", "u1", "z0", "z1",
    )

    def result(self, i: int) -> RobotResult:
        """Robot i's result as the scalar path gives it."""
        from labctl.core.control import ControlOutput

        if i == 0 and self.leader is not None:
            return self.leader
        f = float
        out = ControlOutput(
            (f(self.u0[i]), f(self.u1[i])),
            (f(self.e0[i]), f(self.e1[i])),
            (f(self.z0[i]), f(self.z1[i])),
            STATUS_CODES[self.status[i]],
            ((f(self.m11[i]), f(self.m12[i])), (f(self.m21[i]), f(self.m22[i]))),
            (f(self.ref0[i]), f(self.ref1[i])),
        )
        return RobotResult(out, (f(self.cmd0[i]), f(self.cmd1[i])), bool(self.sat[i]), (f(self.meas0[i]), f(self.meas1[i])))


class ArrayFormationController:
    """The formation controller of ``controller`` over arrays (see the module docstring).

    ``compute(tau, x, y, theta, fresh)`` then ``update(out, v_applied, w_applied)``, like the
    scalar ``compute``/``update``; poses are arrays in graph order, ``fresh`` the mask of poses
    fresh this tick. ``only``: the robots this controller computes (default all).
    """

    def __init__(self, controller: FormationController, only: set[str] | None = None) -> None:
        reason = array_unsupported(controller)
        if reason is not None:
            raise ValueError(f"no array form for this formation: {reason}")
        graph = controller.graph
        self.names = list(graph.order)
        n = self.n = len(self.names)
        index = {name: i for i, name in enumerate(self.names)}
        self.scalar = controller
        self.l = controller.l
        lead = np.zeros(n, dtype=np.intp)
        for name in graph.followers():
            lead[index[name]] = index[graph.leader_of[name]]
        self.lead = lead
        self.only = np.ones(n, dtype=bool) if only is None else np.array([nm in only for nm in self.names])
        geometry = [controller.geometry[name] for name in self.names]
        self.radius = np.array([g.wheel_radius for g in geometry])
        self.half_base = np.array([g.half_base for g in geometry])
        self.w_max = np.array([g.wheel_speed_max for g in geometry])
        law = controller.follower_laws[graph.followers()[0]]
        self.adrc = isinstance(law, FollowerADRC)
        self.singular_margin = law.singular_margin
        self.view_limit = 0.5 * math.pi + law.view_margin_rad
        self.h = law.h
        if self.adrc:
            self.saturation_aware = bool(law.saturation_aware)  # type: ignore[union-attr]
            self.k = law.k  # type: ignore[union-attr]
            self.ad = [ch.ad for ch in law.channels]  # type: ignore[union-attr]
            self.bd = [ch.bd for ch in law.channels]  # type: ignore[union-attr]
            m = len(self.ad[0])
            self.x = [np.zeros((m, n)), np.zeros((m, n))]  # channel d, channel α: rows ê, z₁, …
            self.prev_ref = [np.zeros(n), np.zeros(n)]
        else:
            self.k = law.kp  # type: ignore[union-attr]
            self.ki = law.ki  # type: ignore[union-attr]
            self.integral = [np.zeros(n), np.zeros(n)]
        self.initialised = np.zeros(n, dtype=bool)
        self.leader_state: object | None = None
        self.schedules = ScheduleTable(n, {index[nm]: controller.schedules[nm] for nm in graph.followers()})

    def compute(self, tau: float, x: np.ndarray, y: np.ndarray, theta: np.ndarray, fresh: np.ndarray) -> FormationArrays:
        """Every computable robot's output at reference time τ [s] (poses [m, rad] in graph order)."""
        out = FormationArrays()
        l, lead = self.l, self.lead
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        fx = x + l * cos_t
        fy = y + l * sin_t
        computed = fresh & fresh[lead] & self.only
        computed[0] = False
        dx = fx[lead] - fx
        dy = fy[lead] - fy
        d = np.hypot(dx, dy)
        alpha = _wrap(theta - np.arctan2(dy, dx))
        ref_d, ref_a = self.schedules.at(tau)
        ref_d, ref_a = ref_d.copy(), ref_a.copy()  # the table's arrays are shared across ticks
        e0 = d - ref_d
        e1 = _wrap(alpha - ref_a)
        new = computed & ~self.initialised
        if any_of(new):
            self._initialise(new, e0, e1, ref_d, ref_a)
        k0, k1 = self.k
        if self.adrc:
            z0, z1 = self.x[0][1].copy(), self.x[1][1].copy()
        else:
            z0, z1 = self.ki[0] * self.integral[0], self.ki[1] * self.integral[1]
        c, s = np.cos(alpha), np.sin(alpha)
        coincident = ~(d > MIN_PAIR_DISTANCE_M)
        d_div = np.where(coincident, 1.0, d) if any_of(coincident) else d  # no bearing: stopped, B_ij zero (as the scalar law)
        l_d = l / d_div
        b11, b12, b21, b22 = c, -l * s, -s / d_div, -(1.0 + l_d * c)
        det = -(l_d + c)
        r0 = k0 * e0 + z0
        r1 = k1 * e1 + z1
        u0 = (b22 * r0 - b12 * r1) / det
        u1 = (b11 * r1 - b21 * r0) / det
        singular = (np.abs(det) < self.singular_margin) | ~(np.isfinite(u0) & np.isfinite(u1)) | coincident
        u0[singular] = 0.0
        u1[singular] = 0.0
        if any_of(coincident):
            b11, b12, b21, b22 = (np.where(coincident, 0.0, b) for b in (b11, b12, b21, b22))
        status = np.where(np.abs(_wrap(alpha)) <= self.view_limit, OK, OUT_OF_VIEW).astype(np.int8)
        status[singular] = SINGULAR
        out.m11, out.m12, out.m21, out.m22 = -b11, -b12, -b21, -b22
        out.cmd0, out.cmd1, out.sat = self._saturate(u0, u1)
        out.computed, out.u0, out.u1, out.e0, out.e1, out.z0, out.z1 = computed, u0, u1, e0, e1, z0, z1
        out.status, out.ref0, out.ref1, out.meas0, out.meas1 = status, ref_d, ref_a, d, alpha
        out.leader = None
        if fresh[0] and self.only[0]:
            self._leader(out, tau, Pose(float(x[0]), float(y[0]), float(theta[0])))
        return out

    def _initialise(self, new: np.ndarray, e0: np.ndarray, e1: np.ndarray, ref_d: np.ndarray, ref_a: np.ndarray) -> None:
        """First measurement: ê = e, disturbance estimates zero, η* of this tick (PI: ∫e = 0)."""
        self.initialised |= new
        if self.adrc:
            for ch, e in zip(self.x, (e0, e1)):
                ch[:, new] = 0.0
                ch[0, new] = e[new]
            self.prev_ref[0][new] = ref_d[new]
            self.prev_ref[1][new] = ref_a[new]
        else:
            self.integral[0][new] = 0.0
            self.integral[1][new] = 0.0

    def _saturate(self, u0: np.ndarray, u1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """control.saturate_wheels over arrays: scale (v, ω) into the wheel limit; non-finite → stop."""
        finite = np.isfinite(u0) & np.isfinite(u1)
        peak = (np.abs(u0) + np.abs(self.half_base * u1)) / self.radius
        over = peak > self.w_max
        scale = np.where(over, self.w_max / peak, 1.0)
        cmd0 = np.where(over, u0 * scale, u0)
        cmd1 = np.where(over, u1 * scale, u1)
        sat = over | ~finite
        cmd0[~finite] = 0.0
        cmd1[~finite] = 0.0
        return cmd0, cmd1, sat

    def _leader(self, out: FormationArrays, tau: float, pose: Pose) -> None:
        """The leader's scalar law (eq. 24 / PI), written into index 0 of the arrays."""
        ctl = self.scalar
        law = ctl.leader_law
        ref = ctl.trajectory.point(tau)
        if self.leader_state is None:
            from labctl.core.control import leader_error

            self.leader_state = law.initial_state(leader_error(pose, ref, self.l))
        o = law.compute(self.leader_state, pose, ref)  # type: ignore[arg-type]
        l = self.l
        chi = (pose.x + l * math.cos(pose.theta), pose.y + l * math.sin(pose.theta))
        from labctl.core.formation import _result

        res = out.leader = _result(o, chi, ctl.geometry[self.names[0]])
        out.computed[0] = True
        out.u0[0], out.u1[0] = o.u
        out.e0[0], out.e1[0] = o.e
        out.z0[0], out.z1[0] = o.z_hat
        out.status[0] = STATUS_CODES.index(o.status)
        (out.m11[0], out.m12[0]), (out.m21[0], out.m22[0]) = o.input_matrix
        out.ref0[0], out.ref1[0] = o.reference
        out.cmd0[0], out.cmd1[0] = res.command
        out.sat[0] = res.saturated
        out.meas0[0], out.meas1[0] = chi

    def update(self, out: FormationArrays, v: np.ndarray, w: np.ndarray) -> None:
        """Advance every computed robot's observer/integrator with the applied (v [m/s], ω [rad/s])."""
        if out.leader is not None:
            self.leader_state = self.scalar.leader_law.update(  # type: ignore[arg-type]
                self.leader_state, out.leader.output, (float(v[0]), float(w[0]))
            )
        done = out.computed.copy()
        done[0] = False
        if self.adrc:
            self._advance(out, v, w, done)
        else:
            # conditional integration: frozen where the applied command differs from the raw one
            moving = done & (v == out.u0) & (w == out.u1)
            self.integral[0] = np.where(moving, self.integral[0] + self.h * out.e0, self.integral[0])
            self.integral[1] = np.where(moving, self.integral[1] + self.h * out.e1, self.integral[1])

    def _advance(self, out: FormationArrays, v: np.ndarray, w: np.ndarray, done: np.ndarray) -> None:
        """Reference-step shift of ê, then x ← Ad x + Bd (b, e) per channel (eq. 11 discretised);
        with ``saturation_aware``, ẑ is held where the applied command differs from the computed one.

        The shift is applied to every computed robot: where η* did not change it is ê − 0.0,
        which is ê exactly (the scalar path skips it)."""
        keep_z = done & ((v == out.u0) & (w == out.u1)) if self.saturation_aware else done
        ref_d, ref_a = out.ref0, out.ref1
        prev_d, prev_a = self.prev_ref
        shifts = (ref_d - prev_d, _wrap(ref_a - prev_a))
        b = (out.m11 * v + out.m12 * w, out.m21 * v + out.m22 * w)
        e = (out.e0, out.e1)
        for c in range(2):
            x = self.x[c]
            rows = [x[0] - shifts[c]] + [x[j] for j in range(1, len(x))]
            ad, bd = self.ad[c], self.bd[c]
            new_rows = []
            for i in range(len(x)):
                row = ad[i]
                acc = row[0] * rows[0]
                for j in range(1, len(rows)):
                    acc = acc + row[j] * rows[j]
                new_rows.append(acc + bd[i][0] * b[c] + bd[i][1] * e[c])
            for i, acc in enumerate(new_rows):
                np.copyto(x[i], acc, where=done if i == 0 else keep_z)
        np.copyto(prev_d, ref_d, where=done)
        np.copyto(prev_a, ref_a, where=done)

    def state_of(self, i: int) -> object:
        """Robot i's controller state in the scalar path's form (for inspection and tests)."""
        if i == 0:
            return self.leader_state
        if self.adrc:
            return (
                tuple(float(v) for v in self.x[0][:, i]),
                tuple(float(v) for v in self.x[1][:, i]),
                (float(self.prev_ref[0][i]), float(self.prev_ref[1][i])),
            )
        return (float(self.integral[0][i]), float(self.integral[1][i]))

    def has_state(self, i: int) -> bool:
        return self.leader_state is not None if i == 0 else bool(self.initialised[i])
