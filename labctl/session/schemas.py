"""Typed message models of the session log and the JSON Schemas generated from them.

Every message of ``log.mcap`` is built by calling one of these ``TypedDict`` models (a call
makes a plain dict, so orjson writes it as fast as a literal), and the schema registered for
its channel is :func:`json_schema` of the same model: a key is ``required`` unless the model
marks it ``NotRequired``, and no other key is allowed.

NaN is not JSON. orjson writes a non-finite float (NaN, ±inf: a mocap dropout, an estimate
that blew up) as ``null``, and the reader reads ``null`` back as NaN. A field that may be
non-finite is typed :data:`MaybeFloat`: its schema allows ``number`` or ``null`` and says that
``null`` stands for a non-finite value. A plain ``float`` field must be a finite number.
"""

import types
from typing import Annotated, Any, Literal, NotRequired, TypedDict, Union, get_args, get_origin, get_type_hints

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

NON_FINITE_AS_NULL = "null: the value was not finite (NaN or ±inf) when recorded; read back as NaN"
MaybeFloat = Annotated[float | None, NON_FINITE_AS_NULL]
"""A float that may be non-finite; written as null then."""


class _Doc(str):
    """A description attached to a field with ``Annotated[T, _Doc("...")]``."""


def doc(text: str) -> _Doc:
    return _Doc(text)


# --- labctl's own messages ------------------------------------------------------------------------

Vec2 = tuple[MaybeFloat, MaybeFloat]
Vec3 = tuple[MaybeFloat, MaybeFloat, MaybeFloat]


class RobotTick(TypedDict):
    """One robot's controller output at a tick."""

    u: Annotated[Vec2, doc("raw command before saturation (v m/s, ω rad/s)")]
    e: Annotated[Vec2, doc("tracking error (leader χ − χ* m; follower d − d* m, α − α* rad)")]
    z_hat: Annotated[Vec2, doc("total-disturbance estimate per channel")]
    meas: Annotated[Vec2, doc("measurement (leader χ m; follower d m, α rad)")]
    ref: Annotated[Vec2, doc("set-point (leader χ* m; follower d* m, α* rad)")]
    status: str
    sat: bool


class Tick(TypedDict):
    """A control tick: timing, links, applied e-stop requests and commands, controller state."""

    tick: int
    t: Annotated[float, doc("control time k·h [s]")]
    now: Annotated[float, doc("daemon clock [s]")]
    lateness: Annotated[MaybeFloat, doc("tick lateness [s]")]
    compute: Annotated[MaybeFloat, doc("compute time [s]")]
    link_up: dict[str, bool]
    requests: Annotated[list[tuple[str, str]], doc("e-stop/clear requests applied: (kind, reason)")]
    extra_stops: dict[str, str]
    applied: Annotated[dict[str, tuple[float, float]], doc("applied command (v m/s, ω rad/s)")]
    robots: dict[str, RobotTick]


class PoseFrame(TypedDict):
    """The raw pose frame a tick read."""

    tick: int
    frame_number: int
    receive_time: Annotated[float, doc("daemon clock [s]")]
    capture_time: Annotated[MaybeFloat, doc("sender's capture time [s]; null if unknown")]
    poses: Annotated[dict[str, Vec3], doc("pose per body or robot: x m, y m, θ rad")]
    stamps: NotRequired[Annotated[dict[str, tuple[int, MaybeFloat, float]],
                                  doc("per body: counter, capture s (null if unknown), receive s")]]
    capture_on_daemon_clock: NotRequired[bool]


class SimTruth(TypedDict):
    """Simulation ground truth of a tick."""

    tick: int
    poses: Annotated[dict[str, Vec3], doc("true pose: x m, y m, θ rad")]
    disturbances: Annotated[dict[str, Vec2], doc("injected disturbance per channel")]


class SafetyEvent(TypedDict):
    """A safety event."""

    tick: int
    time_s: Annotated[float, doc("control time [s]")]
    kind: str
    robot: str | None
    reason: str


# --- schema generation -----------------------------------------------------------------------------

_SCALARS: dict[Any, dict[str, Any]] = {
    int: {"type": "integer"},
    float: {"type": "number"},
    str: {"type": "string"},
    bool: {"type": "boolean"},
    type(None): {"type": "null"},
    dict: {"type": "object"},
}


def _is_typeddict(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, dict) and hasattr(tp, "__required_keys__")


def _schema_of(tp: Any, namespace: str) -> dict[str, Any]:
    """The JSON Schema of a type annotation (scalars, unions, lists, tuples, str-keyed dicts,
    int literals, nested TypedDicts)."""
    if tp in _SCALARS:
        return dict(_SCALARS[tp])
    if _is_typeddict(tp):
        return _object_schema(tp, namespace)
    origin, args = get_origin(tp), get_args(tp)
    if origin is Annotated:
        inner = _schema_of(args[0], namespace)
        for extra in args[1:]:  # the outermost description first
            if isinstance(extra, str):
                inner["description"] = f"{extra}; {inner['description']}" if "description" in inner else str(extra)
        return inner
    if origin in (Union, types.UnionType):
        parts = [_schema_of(a, namespace) for a in args]
        if all(set(p) <= {"type", "description"} for p in parts):
            out: dict[str, Any] = {"type": [p["type"] for p in parts]}
            notes = [p["description"] for p in parts if "description" in p]
            if notes:
                out["description"] = "; ".join(notes)
            return out
        return {"anyOf": parts}
    if origin is list:
        return {"type": "array", "items": _schema_of(args[0], namespace)}
    if origin is tuple:
        items = [_schema_of(a, namespace) for a in args]
        out = {"type": "array", "minItems": len(items), "maxItems": len(items)}
        if all(i == items[0] for i in items):
            out["items"] = items[0]
        else:
            out["prefixItems"] = items
        return out
    if origin is dict:
        if args[0] is not str:
            raise TypeError(f"JSON object keys are strings, not {args[0]!r}")
        return {"type": "object", "additionalProperties": _schema_of(args[1], namespace)}
    if origin is Literal:
        return {"enum": list(args)}
    raise TypeError(f"no JSON Schema for {tp!r}")


def _object_schema(model: type, namespace: str) -> dict[str, Any]:
    hints = get_type_hints(model, include_extras=True)
    props = {}
    for key, tp in hints.items():
        if get_origin(tp) is NotRequired:
            tp = get_args(tp)[0]
        props[key] = _schema_of(tp, namespace)
    out: dict[str, Any] = {"title": f"{namespace}.{model.__name__}", "type": "object", "properties": props,
                           "required": [k for k in hints if k in model.__required_keys__],
                           "additionalProperties": False}
    if model.__doc__:
        out["description"] = " ".join(model.__doc__.split())
    return out


def json_schema(model: type, namespace: str = "labctl") -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a TypedDict model, titled ``<namespace>.<Model>``."""
    return {"$schema": SCHEMA_DIALECT, **_object_schema(model, namespace)}


__all__ = [
    "NON_FINITE_AS_NULL",
    "MaybeFloat",
    "PoseFrame",
    "RobotTick",
    "SafetyEvent",
    "SimTruth",
    "Tick",
    "doc",
    "json_schema",
]
