"""Load and validate a YAML configuration file, refusing it with a precise reason.

Whatever the bytes, loading either returns a validated model or raises ConfigError; every message is
one line of bounded length that names the file, the line, the field and the reason (a value quoted in
it is cut short, never echoed whole). Refused before validation: a file larger than `MAX_FILE_BYTES`,
text that is not UTF-8, an empty document, nesting deeper than `MAX_DEPTH`, aliases that expand to more
than `MAX_NODES` nodes, and the same key twice in one mapping (YAML would silently keep the last one).
Validation lists every error of the file, not only the first.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from config.schema import Config, RuleError

DEFAULT_SITE = "site.yaml"
MAX_FILE_BYTES = 1 << 20  # a site file is a few kB
MAX_DEPTH = 32  # the schema nests 4 levels deep
MAX_NODES = 100_000  # after alias expansion (a "billion laughs" file expands to 10^9)
MAX_QUOTE = 60  # characters of an input value or key shown in a message
MAX_FIELD = 100
MAX_REASON = 160
_MERGE_TAG = "tag:yaml.org,2002:merge"

M = TypeVar("M", bound=BaseModel)


def short(text: str, limit: int = MAX_QUOTE) -> str:
    """`text` on one line and at most `limit` characters (cut in the middle of a long value)."""
    one = " ".join(str(text).split())
    return one if len(one) <= limit else one[: limit - 5] + "[...]"


@dataclass(frozen=True, slots=True)
class ConfigIssue:
    """One fault of a configuration: the field path (empty = the document), why, and the 1-based line."""

    field: str
    reason: str
    line: int | None = None


class ConfigError(ValueError):
    """An invalid configuration file: which file, which field, why, and where; `issues` holds them all.

    `str()` is one line: the first issue, and how many more there are. `lines()` gives one line per issue.
    """

    def __init__(
        self,
        file: str,
        field: str,
        reason: str,
        line: int | None = None,
        *,
        more: Sequence[ConfigIssue] = (),
    ) -> None:
        self.file = short(file, 120)
        first = ConfigIssue(short(field, MAX_FIELD), short(reason, MAX_REASON), line)
        self.issues: tuple[ConfigIssue, ...] = (first, *more)
        self.field, self.reason, self.line = first.field, first.reason, first.line
        extra = len(self.issues) - 1
        tail = f" [and {extra} more error{'s' if extra > 1 else ''}]" if extra else ""
        super().__init__(self._text(first) + tail)

    def _text(self, issue: ConfigIssue) -> str:
        where = f"{self.file}:{issue.line}" if issue.line is not None else self.file
        return f"{where}: {issue.field or '<document>'}: {issue.reason}"

    def lines(self) -> list[str]:
        """One line per issue, in the order of the file."""
        return [self._text(issue) for issue in self.issues]


def default_config_path() -> Path:
    """The embedded defaults of the reference site."""
    return Path(str(resources.files("config") / DEFAULT_SITE))


class NotRegularFile(OSError):
    """`read_regular_file` was given a folder, a named pipe, a device or a socket (`kind` says which)."""

    def __init__(self, kind: str) -> None:
        super().__init__(f"{kind}, not a regular file")
        self.kind = kind


def file_kind(mode: int) -> str:
    """What an `os.stat` mode is, in words: "a regular file", "a directory", "a named pipe", ..."""
    for test, kind in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device")):  # fmt: skip
        if test(mode):
            return kind
    return "a special file"


def read_regular_file(path: str | Path, limit: int) -> bytes:
    """At most `limit` bytes of a regular file; NotRegularFile for anything else, never waiting: a named
    pipe is opened without blocking (a plain open would wait for a writer forever), then refused."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        kind = file_kind(os.fstat(fd).st_mode)
        if kind != "a regular file":
            raise NotRegularFile(kind)
        os.set_blocking(fd, True)
        data = b""
        while len(data) < limit and (block := os.read(fd, limit - len(data))):
            data += block
        return data
    finally:
        os.close(fd)


def load_config(path: str | Path | None = None) -> Config:
    """Load the site configuration; `None` loads the embedded defaults."""
    return load_model(Config, default_config_path() if path is None else Path(path))


def load_model(model: type[M], path: Path) -> M:
    """Read `path` (at most MAX_FILE_BYTES) and validate it against `model`; ConfigError on any fault."""
    name = str(path)
    try:
        data = read_regular_file(path, MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read the file: {exc.strerror or exc}") from exc
    return parse_model(model, data, name)


def parse_model(model: type[M], data: str | bytes, name: str = "<string>") -> M:
    """Parse YAML text (or UTF-8 bytes) and validate it against `model`; ConfigError on any fault."""
    node, tree = _parse_yaml(data, name)
    try:
        return model.model_validate(tree)
    except ValidationError as exc:
        issues = [issue for err in exc.errors() for issue in _issues(err, node)]
        first = issues[0]
        raise ConfigError(name, first.field, first.reason, first.line, more=issues[1:]) from exc
    except (ValueError, TypeError, RecursionError) as exc:  # a validator that failed in an unforeseen way
        raise ConfigError(name, "", f"cannot be validated: {type(exc).__name__}: {exc}") from exc


def _parse_yaml(data: str | bytes, name: str) -> tuple[yaml.Node, dict[str, Any]]:
    """The composed root node and the constructed mapping of a single YAML document."""
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(name, "", f"the file is larger than {MAX_FILE_BYTES} bytes: not a configuration")
    if isinstance(data, bytes):
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            line = data[: exc.start].count(b"\n") + 1
            byte = data[exc.start]
            raise ConfigError(
                name, "", f"not UTF-8 text: byte 0x{byte:02x} (save the file as UTF-8)", line
            ) from exc
    else:
        text = data
    loader: _StrictLoader | None = None
    try:
        loader = _StrictLoader(text)  # the reader refuses unprintable characters here already
        node = loader.get_single_node()
        if node is None:
            raise ConfigError(name, "", "empty file: nothing to load (write {} to mean every default)")
        _check_expansion(node)
        tree: Any = loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise ConfigError(name, "", f"not valid YAML: {_yaml_problem(exc)}", _yaml_line(exc, text)) from exc
    except RecursionError as exc:  # not expected past the depth check; never a traceback
        raise ConfigError(name, "", f"not valid YAML: nested deeper than {MAX_DEPTH} levels") from exc
    finally:
        if loader is not None:
            loader.dispose()
    if not isinstance(tree, dict):
        raise ConfigError(name, "", f"the top level must be a mapping, not {type(tree).__name__}", 1)
    return node, tree


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses nesting deeper than MAX_DEPTH, duplicate keys, and values that Python
    cannot construct (an integer of thousands of digits, a date that does not exist) with their line."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise yaml.composer.ComposerError(
                    None,
                    None,
                    f"nested deeper than {MAX_DEPTH} levels",
                    self.peek_event().start_mark,  # type: ignore[no-untyped-call]
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_mapping_node(self, anchor: Any) -> yaml.MappingNode:
        node: yaml.MappingNode = super().compose_mapping_node(anchor)
        seen: set[tuple[str, str]] = set()
        for key, _ in node.value:
            if not isinstance(key, yaml.ScalarNode) or key.tag == _MERGE_TAG:
                continue
            ident = (key.tag, key.value)
            if ident in seen:
                raise yaml.composer.ComposerError(
                    None, None, f"duplicate key {short(key.value)!r} (each key once per mapping)",
                    key.start_mark,
                )  # fmt: skip
            seen.add(ident)
        return node

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except yaml.YAMLError:
            raise
        except (ValueError, TypeError, OverflowError) as exc:
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read {short(str(node.value))!r}: {exc}", node.start_mark
            ) from exc


def _check_expansion(root: yaml.Node) -> None:
    """Refuse aliases that expand to more than MAX_NODES nodes, or that refer to themselves."""
    sizes: dict[int, int] = {}
    busy: set[int] = set()

    def size(node: yaml.Node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in busy:
            raise yaml.composer.ComposerError(None, None, "an alias refers to itself", node.start_mark)
        busy.add(key)
        total = 1
        if isinstance(node, yaml.SequenceNode):
            total += sum(size(child) for child in node.value)
        elif isinstance(node, yaml.MappingNode):
            total += sum(size(k) + size(v) for k, v in node.value)
        busy.discard(key)
        if total > MAX_NODES:
            raise yaml.composer.ComposerError(
                None, None, f"aliases expand to more than {MAX_NODES} nodes", node.start_mark
            )
        sizes[key] = total
        return total

    size(root)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    problem = getattr(exc, "problem", None)
    if problem:
        return short(str(problem), MAX_REASON - 20)
    if isinstance(exc, yaml.reader.ReaderError):
        char = exc.character
        code = ord(char) if isinstance(char, str) else int(char)
        return f"unacceptable character #x{code:04x} (control characters are not allowed)"
    return short(str(exc).split("\n", 1)[0], MAX_REASON - 20)


def _yaml_line(exc: yaml.YAMLError, text: str) -> int | None:
    mark = getattr(exc, "problem_mark", None)
    if mark is not None:
        return int(mark.line) + 1
    if isinstance(exc, yaml.reader.ReaderError):
        return text[: exc.position].count("\n") + 1
    return None


def _issues(err: Any, node: yaml.Node) -> list[ConfigIssue]:
    rule = err.get("ctx", {}).get("error")
    if isinstance(rule, RuleError):  # cross-field rules: each at its own field
        loc = tuple(err["loc"])
        return [
            ConfigIssue(short(".".join(str(p) for p in (*loc, field)), MAX_FIELD), short(reason, MAX_REASON),
                        _line_of(node, (*loc, *field.split("."))))
            for field, reason in rule.broken
        ]  # fmt: skip
    return [_issue(err, node)]


def _issue(err: Any, node: yaml.Node) -> ConfigIssue:
    loc = tuple(err["loc"])
    field = ".".join(str(p) for p in loc)
    reason = str(err["msg"])
    if err["type"] == "extra_forbidden":
        reason = "unknown key (not part of the schema)"
    elif "input" in err and err["type"] not in ("missing", "value_error"):
        reason = f"{short(reason, MAX_REASON - MAX_QUOTE - 8)} (got {short(repr(err['input']))})"
    return ConfigIssue(short(field, MAX_FIELD), short(reason, MAX_REASON), _line_of(node, loc))


def _line_of(node: yaml.Node | None, loc: tuple[Any, ...]) -> int | None:
    """1-based line of the deepest YAML node on the path `loc` that exists in the document."""
    line = None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if k.value == str(key):
                    line = k.start_mark.line + 1
                    node = v
                    break
            else:
                return line
        elif isinstance(node, yaml.SequenceNode) and str(key).isdigit() and int(key) < len(node.value):
            node = node.value[int(key)]  # an int from pydantic, a digit string from a RuleError's path
            line = node.start_mark.line + 1
        else:
            return line
    return line
