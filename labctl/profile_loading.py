"""Bounded reading of profile YAML: a hostile file is refused before Python objects are built.

Limits, each refused with :class:`labctl.errors.ProfileError` naming the place (line, and the
key path such as ``robots.1.name``), the value and what was expected:

* a file of at most ``MAX_PROFILE_BYTES`` (1 MiB), a regular file, UTF-8 text without NUL bytes;
* at most ``MAX_DEPTH`` nested collections, ``MAX_ALIASES`` alias uses (``*name``) and
  ``MAX_NODES`` nodes once aliases are expanded (so alias bombs are refused while composing,
  before anything is constructed), no alias of a collection inside itself;
* each key once per mapping (a YAML merge ``<<`` may still be overridden);
* integers of at most ``MAX_INT_DIGITS`` characters, strings without control characters.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent
from yaml.nodes import MappingNode, ScalarNode
from yaml.resolver import Resolver

from labctl.errors import ProfileError

try:  # libyaml's parser when present (about 5x faster); the composer stays ours
    from yaml.cyaml import CParser as _Parser
except ImportError:  # pragma: no cover - PyYAML without libyaml
    _Parser = None
from yaml.parser import Parser
from yaml.reader import Reader
from yaml.scanner import Scanner

MAX_PROFILE_BYTES = 1 << 20
MAX_DEPTH = 32
MAX_ALIASES = 256
MAX_NODES = 30_000
MAX_INT_DIGITS = 40

_INT_TAG = "tag:yaml.org,2002:int"
_MERGE_TAG = "tag:yaml.org,2002:merge"
_CONTROL = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def _shown(value: str, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _BoundedComposer(Composer):
    """Composer that tracks depth, alias uses, expanded size and key paths as it goes."""

    def _start_budget(self, source: str) -> None:
        self._source = source
        self._depth = 0
        self._aliases = 0
        self._weight: dict[int, int] = {}
        self._nodes = 0
        self._path: list[object] = []

    def _where(self, mark) -> str:
        path = ".".join("(key)" if p is None else str(p) for p in self._path) or "top level"
        if len(path) > 80:
            path = "..." + path[-77:]
        line = f"line {mark.line + 1}" if mark is not None else "?"
        return f"{self._source}: {path} ({line})"

    def _refuse(self, mark, what: str) -> ProfileError:
        return ProfileError(f"{self._where(mark)}: {what}")

    def compose_node(self, parent, index):
        labelled = parent is not None
        if labelled:
            self._path.append(index.value if isinstance(index, ScalarNode) else index)
        if self.check_event(AliasEvent):
            event = self.peek_event()
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                raise self._refuse(event.start_mark, f"alias *{event.anchor} is alias use {self._aliases}; "
                                   f"expected at most {MAX_ALIASES} aliases in a profile")
            node = super().compose_node(parent, index)
            if id(node) not in self._weight:
                raise self._refuse(event.start_mark, f"alias *{event.anchor} refers to a collection that contains it; "
                                   "expected no recursive aliases")
            self._count(self._weight[id(node)], event.start_mark)
        else:
            self._depth += 1
            if self._depth > MAX_DEPTH:
                raise self._refuse(self.peek_event().start_mark,
                                   f"nesting depth {self._depth}; expected at most {MAX_DEPTH} nested collections")
            self._count(1, self.peek_event().start_mark)
            node = super().compose_node(parent, index)
            self._depth -= 1
            if isinstance(node, ScalarNode):
                weight = 1
            elif isinstance(node, MappingNode):
                weight = 1 + sum(self._weight[id(k)] + self._weight[id(v)] for k, v in node.value)
            else:
                weight = 1 + sum(self._weight[id(v)] for v in node.value)
            self._weight[id(node)] = weight
        if labelled:
            self._path.pop()
        return node

    def _count(self, nodes: int, mark) -> None:
        """Add nodes to the document's expanded size; refuse past MAX_NODES (early, while composing)."""
        self._nodes += nodes
        if self._nodes > MAX_NODES:
            raise self._refuse(mark, f"the document expands to more than {MAX_NODES} YAML nodes (an alias counts "
                               "its whole target each time it is used); expected a profile-sized document")

    def compose_scalar_node(self, anchor):
        node = super().compose_scalar_node(anchor)
        bad = _CONTROL.search(node.value)
        if bad:
            raise self._refuse(node.start_mark, f"string {_shown(node.value)} contains the control character "
                               f"U+{ord(bad.group()):04X}; expected printable text")
        if node.tag == _INT_TAG and len(node.value) > MAX_INT_DIGITS:
            raise self._refuse(node.start_mark, f"integer {node.value[:20]}... of {len(node.value)} characters; "
                               f"expected at most {MAX_INT_DIGITS}")
        return node

    def compose_mapping_node(self, anchor):
        node = super().compose_mapping_node(anchor)
        seen: dict[tuple[str, str], int] = {}
        for key, _ in node.value:
            if not isinstance(key, ScalarNode) or key.tag == _MERGE_TAG:
                continue
            ident = (key.tag, key.value)
            if ident in seen:
                self._path.append(key.value)
                error = self._refuse(key.start_mark, f"duplicate key {key.value!r} (first on line {seen[ident]}); "
                                     "expected each key once per mapping")
                self._path.pop()
                raise error
            seen[ident] = key.start_mark.line + 1
        return node


if _Parser is not None:

    class _Events(_Parser):
        """libyaml's event stream."""

else:  # pragma: no cover - PyYAML without libyaml

    class _Events(Reader, Scanner, Parser):
        """PyYAML's pure-Python event stream."""

        def __init__(self, stream: str) -> None:
            Reader.__init__(self, stream)
            Scanner.__init__(self)
            Parser.__init__(self)


class BoundedLoader(_BoundedComposer, _Events, SafeConstructor, Resolver):
    """yaml SafeLoader with the limits of this module (libyaml's parser when available)."""

    def __init__(self, stream: str, source: str = "<profile>") -> None:
        _Events.__init__(self, stream)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        self._start_budget(source)


def load_yaml_text(text: str, source: str = "<profile>") -> object:
    """Parse one YAML document under the limits; ProfileError on anything refused."""
    loader = None
    try:
        loader = BoundedLoader(text, source)
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        raise ProfileError(f"{source}: not valid YAML: {exc}") from None
    finally:
        if loader is not None:
            loader.dispose()


def read_profile_text(path: str | Path) -> str:
    """The text of a profile file: a regular file of at most MAX_PROFILE_BYTES, UTF-8, no NUL byte."""
    path = Path(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such profile file") from None
    except (OSError, ValueError) as exc:
        raise ProfileError(f"{path}: cannot read profile ({getattr(exc, 'strerror', None) or exc})") from None
    if not stat.S_ISREG(info.st_mode):
        raise ProfileError(f"{path}: not a regular file (a directory, FIFO or device); expected a YAML profile file")
    if info.st_size > MAX_PROFILE_BYTES:
        raise ProfileError(f"{path}: {info.st_size} bytes; expected a profile of at most {MAX_PROFILE_BYTES} bytes")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_PROFILE_BYTES + 1)
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read profile ({exc.strerror})") from None
    if len(data) > MAX_PROFILE_BYTES:
        raise ProfileError(f"{path}: more than {MAX_PROFILE_BYTES} bytes; expected a profile of at most that size")
    return decode_profile_bytes(data, str(path))


def decode_profile_bytes(data: bytes, source: str) -> str:
    """UTF-8 text, or ProfileError naming the offset and line of the first NUL or undecodable byte."""
    nul = data.find(b"\x00")
    if nul >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise ProfileError(f"{source}: NUL byte at offset {nul} (line {line}): a binary file? expected UTF-8 YAML text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ProfileError(
            f"{source}: byte 0x{data[exc.start]:02x} at offset {exc.start} (line {line}) is not UTF-8; "
            "expected UTF-8 YAML text"
        ) from None
