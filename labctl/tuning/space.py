"""The search space: per role (leader, follower), ζ, ω [rad/s] and W̄ [rad/s]^½ of the ADRC
(eqs. 13, 16, 23, 27) — one value for both channels of the role, or one per channel — and the
number of extended states m ∈ 1..4.

A parameter set is a flat mapping ``{"leader.zeta": 7.0, …, "leader.extended_states": 1}``, with
per-channel keys ``"leader.zeta.0"``, ``"leader.zeta.1"`` instead when the channels are searched apart;
:func:`candidate_data` applies it to a profile's data. Values are rounded to
:data:`SIGNIFICANT` digits before use, so the profile that was simulated is the one written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from labctl.errors import ProfileError
from labctl.profile import Profile

ROLES = ("leader", "follower")
SECTIONS = {"leader": "leader_gains", "follower": "follower_gains"}
CHANNELS = {"leader": ("x", "y"), "follower": ("d", "alpha")}
SIGNIFICANT = 3


@dataclass(frozen=True)
class Bounds:
    """Log-uniform ranges of the gains searched (ζ [-], ω [rad/s], W̄ [rad/s]^½) and of m."""

    zeta: tuple[float, float] = (0.5, 10.0)
    omega: tuple[float, float] = (5.0, 60.0)
    wbar: tuple[float, float] = (0.5, 2.5)
    extended_states: tuple[int, int] = (1, 4)


def roles_for(profile: Profile, robots: list[str] | None) -> tuple[str, ...]:
    """The gain sections to tune: roles (``leader``, ``follower``/``followers``) or robot names
    (a robot stands for its role: the profile has one gain section per role)."""
    if not robots:
        return ROLES
    graph = profile.graph()
    picked: set[str] = set()
    for item in robots:
        if item in ("leader", "follower", "followers"):
            picked.add(item.removesuffix("s"))
        elif item in graph.order:
            picked.add("leader" if item == graph.root else "follower")
        else:
            raise ProfileError(
                f"--robots {item!r}: expected leader, followers or a robot of {profile.name} ({', '.join(graph.order)})"
            )
    return tuple(r for r in ROLES if r in picked)


def rounded(value: float) -> float:
    """``value`` to :data:`SIGNIFICANT` significant digits."""
    if value == 0.0 or not math.isfinite(value):
        return value
    return round(value, SIGNIFICANT - 1 - math.floor(math.log10(abs(value))))


GAINS = ("zeta", "omega", "wbar")


def keys(role: str, field: str, per_channel: bool) -> list[str]:
    """The parameter keys of one gain of a role: one shared by both channels, or one per channel."""
    return [f"{role}.{field}.{c}" for c in range(2)] if per_channel else [f"{role}.{field}"]


def channel_value(params: dict[str, float | int], role: str, field: str, c: int) -> float:
    """Gain ``field`` of channel ``c`` of ``role``: its own key, else the role's shared one."""
    return float(params.get(f"{role}.{field}.{c}", params.get(f"{role}.{field}")))  # type: ignore[arg-type]


def params_of(profile: Profile, roles: tuple[str, ...], per_channel: bool = True) -> dict[str, float | int]:
    """The profile's own gains as a parameter set (the search starts from them); shared keys take
    the geometric mean of the two channels."""
    out: dict[str, float | int] = {}
    for role in roles:
        gains = getattr(profile, SECTIONS[role])
        for field in GAINS:
            pair = [float(v) for v in getattr(gains, field)]
            values = pair if per_channel else [math.sqrt(pair[0] * pair[1])]
            out.update(zip(keys(role, field, per_channel), values))
        out[f"{role}.extended_states"] = int(gains.extended_states)
    return out


def candidate_data(base: dict, params: dict[str, float | int]) -> dict:
    """Profile data (``model_dump(mode="json")``) with the gains of ``params`` (rounded) in place."""
    data = dict(base)
    for role in ROLES:
        if f"{role}.extended_states" not in params:
            continue
        section = dict(data[SECTIONS[role]])
        for field in GAINS:
            section[field] = [rounded(channel_value(params, role, field, c)) for c in range(2)]
        section["extended_states"] = int(params[f"{role}.extended_states"])
        data[SECTIONS[role]] = section
    return data


def describe(params: dict[str, float | int]) -> str:
    """``leader ζ 1.0/1.0 ω 15/15 W̄ 1.2/1.2 m 2; follower …`` for progress lines."""
    parts = []
    for role in ROLES:
        if f"{role}.extended_states" not in params:
            continue
        zeta, omega, wbar = ("/".join(f"{rounded(channel_value(params, role, f, c)):g}" for c in range(2)) for f in GAINS)
        parts.append(f"{role} ζ {zeta} ω {omega} W̄ {wbar} m {params[f'{role}.extended_states']}")
    return "; ".join(parts)
