"""Decoding and checking the session log's own records in one pass, from the writer's models.

The reader decodes every ``/labctl/*`` message with a :mod:`msgspec` decoder typed by the
message model of :mod:`labctl.session.schemas` (the same TypedDicts the recorder builds its
messages with and registers as JSON Schemas), so a record of the wrong shape is found while it
is parsed, in C, instead of by a second walk over the decoded dicts in Python (that walk cost
about as much as the JSON decoding itself). The result is the same plain dicts and lists
orjson gives, with the same numbers bit for bit.

What the reader accepts is the model, translated as follows:

* a tuple of one type (a vector ``[v, ω]``, a pose ``[x, y, θ]``) reads as a list of exactly
  that many items; a tuple of mixed types (a body stamp) reads as a tuple, checked per item;
* a JSON integer reads as a float where the model says float (the recorder writes floats);
* an integer (a tick, a frame number, a body's counter) must fit in int64
  (:data:`INT64_MIN` … :data:`INT64_MAX`), as the array tick and the Zenoh codec hold it: a
  crafted frame number of 2^63 is a malformed record, not an overflow deep in a replay;
* fields the reader has always read as optional stay optional (:data:`OPTIONAL`): a tick's
  ``requests``, ``extra_stops``, ``lateness`` and ``compute``, a frame's ``stamps``; and a
  tick's ``extra_stops`` and a frame's ``stamps`` may be ``null`` (:data:`NULLABLE`);
* keys the model does not have are dropped (labctl writes none; the schema forbids them).
"""

from __future__ import annotations

import operator
import types
from functools import cache, reduce
from typing import Annotated, Any, NotRequired, TypedDict, Union, get_args, get_origin, get_type_hints

import msgspec

from labctl.session.format import MODELS as TOPIC_MODELS  # topic -> the model its messages are built with

OPTIONAL: dict[str, tuple[str, ...]] = {"Tick": ("requests", "extra_stops", "lateness", "compute"), "PoseFrame": ("stamps",)}
"""Keys of a model that the reader reads as optional, per model name."""
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
INT64 = Annotated[int, msgspec.Meta(ge=INT64_MIN, le=INT64_MAX)]
"""An integer as the reader accepts it: what an int64 holds (JSON and msgspec read up to 2^64 and beyond)."""
NULLABLE: dict[str, tuple[str, ...]] = {"Tick": ("extra_stops",), "PoseFrame": ("stamps",)}
"""Keys of a model that the reader also reads as ``null`` (none), per model name."""


def _reader_type(tp: Any) -> Any:
    """The msgspec type that reads what the schema type ``tp`` describes (see the module docstring)."""
    if isinstance(tp, type) and issubclass(tp, dict) and hasattr(tp, "__required_keys__"):
        return _reader_model(tp)
    origin, args = get_origin(tp), get_args(tp)
    if tp is int:
        return INT64
    if origin is Annotated:
        return _reader_type(args[0])
    if origin in (Union, types.UnionType):
        return reduce(operator.or_, (_reader_type(a) for a in args))
    if origin is tuple:
        items = [_reader_type(a) for a in args]
        if all(i == items[0] for i in items):
            return Annotated[list[items[0]], msgspec.Meta(min_length=len(items), max_length=len(items))]  # type: ignore[valid-type]
        return tuple[tuple(items)]
    if origin is list:
        return list[_reader_type(args[0])]  # type: ignore[misc]
    if origin is dict:
        return dict[str, _reader_type(args[1])]  # type: ignore[misc]
    return tp


@cache
def _reader_model(model: type) -> type:
    hints = get_type_hints(model, include_extras=True)
    fields = {}
    for key, tp in hints.items():
        optional = get_origin(tp) is NotRequired
        inner = _reader_type(get_args(tp)[0] if optional else tp)
        if key in NULLABLE.get(model.__name__, ()):
            inner = inner | None
        fields[key] = NotRequired[inner] if optional or key in OPTIONAL.get(model.__name__, ()) else inner
    return TypedDict(f"Read{model.__name__}", fields)  # type: ignore[operator]


@cache
def decoder(topic: str) -> msgspec.json.Decoder:
    """The checking JSON decoder of one of labctl's own topics."""
    return msgspec.json.Decoder(_reader_model(TOPIC_MODELS[topic]))


VERIFY_FIELDS: dict[str, tuple[str, ...]] = {
    "Tick": ("tick", "now", "link_up", "requests", "extra_stops", "applied"),
    "PoseFrame": ("tick", "frame_number", "receive_time", "capture_time", "poses", "stamps", "capture_on_daemon_clock"),
    "SafetyEvent": ("tick", "time_s", "kind", "robot", "reason"),
}
"""Per model, the fields a bit-for-bit verify uses (a model not named here it does not read)."""


@cache
def verify_decoder(topic: str) -> msgspec.json.Decoder | None:
    """A decoder of only the fields a verify uses, checked as :func:`decoder` checks them; the
    other keys (a tick's controller state) are parsed as JSON but neither typed nor built (a
    third of a tick's cost). None for a topic a verify does not read (the simulation's truth).
    Whatever it accepts in a log that :func:`decoder` reads whole, it reads the same."""
    model = TOPIC_MODELS[topic]
    keep = VERIFY_FIELDS.get(model.__name__)
    if keep is None:
        return None
    full = _reader_model(model)
    hints = get_type_hints(full, include_extras=True)
    fields = {key: tp for key, tp in hints.items() if key in keep}
    if len(fields) == len(hints):
        return decoder(topic)
    return msgspec.json.Decoder(TypedDict(f"Verify{model.__name__}", fields))  # type: ignore[operator]


RecordError = msgspec.DecodeError
"""Raised by a decoder for a record that is not JSON or not of its model (ValidationError is one)."""


def problem(topic: str, record: object) -> str:
    """What is wrong with an already decoded record of ``topic``, by the same rules ('' if nothing)."""
    try:
        msgspec.convert(record, _reader_model(TOPIC_MODELS[topic]))
    except msgspec.ValidationError as exc:
        return f"malformed: {exc}"
    return ""
