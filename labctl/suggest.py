""""Did you mean …?" for mistyped names: profile names, profile keys, ``--set`` paths.

Standard library only (difflib) plus, for :func:`fields_at`, whatever pydantic model is given.
"""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Iterable, Sequence

CUTOFF = 0.6
"""difflib similarity ratio a candidate needs to be suggested (0..1)."""


def closest(word: str, candidates: Iterable[str], n: int = 1) -> list[str]:
    """Up to ``n`` candidates most similar to ``word`` (case-insensitive), best first."""
    pool = {c.lower(): c for c in candidates}
    return [pool[m] for m in difflib.get_close_matches(word.lower(), list(pool), n=n, cutoff=CUTOFF)]


def did_you_mean(word: str, candidates: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest candidate, or ``""`` when none is close."""
    best = closest(word, candidates)
    return f"; did you mean {best[0]!r}?" if best else ""


def _models_in(annotation: object) -> list[type]:
    """The pydantic model classes an annotation can hold (through Optional, Union, list, dict, Annotated)."""
    found: list[type] = []
    stack = [annotation]
    while stack:
        a = stack.pop()
        if isinstance(a, type) and hasattr(a, "model_fields"):
            found.append(a)
            continue
        origin = typing.get_origin(a)
        if origin is typing.Annotated:
            stack.append(typing.get_args(a)[0])
        elif origin in (typing.Union, types.UnionType, list, tuple, set, frozenset, dict, Sequence):
            args = typing.get_args(a)
            stack.extend(args[1:] if origin is dict else args)
    return found


def fields_at(model: type, loc: Sequence[object]) -> set[str]:
    """Field names (and aliases) valid at the parent of ``loc`` in ``model``: the names a mistyped
    last key of ``loc`` could have meant. Unknown steps (union tags, indices) keep the current models."""
    models = [model]
    for step in loc[:-1]:
        if not isinstance(step, str):
            continue
        inner = [m for cls in models if step in cls.model_fields for m in _models_in(cls.model_fields[step].annotation)]
        if inner:
            models = inner
        elif any(step in cls.model_fields for cls in models):
            return set()  # a plain field (a dict of options): its keys are not known here
    names: set[str] = set()
    for cls in models:
        for name, info in cls.model_fields.items():
            names.add(name)
            if isinstance(info.alias, str):
                names.add(info.alias)
    return names
