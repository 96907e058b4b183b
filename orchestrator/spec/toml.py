"""Reading a user's TOML file: every problem at once, each with its key path and line.
"""
from __future__ import annotations

import math
import tomllib


class ScenarioError(ValueError):
    """A scenario file has problems; ``problems`` lists each one with its location."""

    def __init__(self, path, problems):
        self.path = path
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{path}: {len(self.problems)} problem(s):\n{lines}")


# ----------------------------------------------------------- line numbers
def _scan_value(text: str, depth: int = 0):
    """Bracket depth after ``text`` (strings and comments skipped) and an open multi-line string delimiter."""
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c == "#":
            break
        if c in "\"'":
            triple = text[i:i + 3]
            if triple in ('"""', "'''"):
                end = text.find(triple, i + 3)
                if end < 0:
                    return depth, triple
                i = end + 3
                continue
            j = i + 1
            while j < n and text[j] != c:
                j += 2 if (c == '"' and text[j] == "\\") else 1
            i = j + 1
            continue
        if c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        i += 1
    return depth, None


def _split_key(key: str) -> tuple:
    parts, cur, quote = [], "", None
    for c in key.strip():
        if quote:
            if c == quote:
                quote = None
            else:
                cur += c
        elif c in "\"'":
            quote = c
        elif c == ".":
            parts.append(cur.strip())
            cur = ""
        else:
            cur += c
    parts.append(cur.strip())
    return tuple(parts)


def _key_end(line: str) -> int:
    """Index of the '=' that ends the key of a key/value line (-1 if none)."""
    quote = None
    for i, c in enumerate(line):
        if quote:
            if c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c == "=":
            return i
        elif c == "#":
            return -1
    return -1


def toml_key_lines(text: str) -> dict:
    """Line number (1-based) of every table header and key of a TOML text, by key path.

    Paths are tuples such as ``("simulation", "stop_time")``, ``("bonds", 0,
    "sign")`` (arrays of tables are indexed from 0) or ``("units", "beam",
    "parameters", "EI")``. Multi-line arrays and strings are skipped over, and
    comments are ignored, so a key is found on its own line, never in a comment
    or another table.
    """
    out, counters, current = {}, {}, ()
    depth, open_str = 0, None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if open_str:
            if open_str in raw:
                depth, open_str = _scan_value(raw[raw.index(open_str) + 3:], depth)
            continue
        if depth > 0:
            depth, open_str = _scan_value(raw, depth)
            continue
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("[["):
            end = line.find("]]")
            path = _split_key(line[2:end])
            counters[path] = counters.get(path, -1) + 1
            current = path + (counters[path],)
            out.setdefault(path, lineno)
            out[current] = lineno
            continue
        if line.startswith("["):
            current = _split_key(line[1:line.find("]")])
            out.setdefault(current, lineno)
            continue
        eq = _key_end(line)
        if eq < 0:
            continue
        out.setdefault(current + _split_key(line[:eq]), lineno)
        depth, open_str = _scan_value(line[eq + 1:], 0)
    return out


class _Problems:
    """Problems of one file, each with its location: ``where (line N): message``."""

    def __init__(self, lines: dict):
        self.lines = lines
        self.items = []

    def line(self, key):
        if key is None:
            return None
        key = tuple(key)
        while key:
            if key in self.lines:
                return self.lines[key]
            key = key[:-1]
        return None

    def add(self, where, message, key=None):
        line = self.line(key)
        self.items.append(f"{where}{f' (line {line})' if line else ''}: {message}")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(p, where, value, key, positive=False, allow_zero=True):
    """A finite number (int or float; booleans are not numbers), optionally >= 0 or > 0; None if invalid."""
    if not _is_number(value) or not math.isfinite(float(value)):
        p.add(where, f"must be a finite number; got {_show(value)}", key)
        return None
    v = float(value)
    if positive and (v < 0 or (v == 0 and not allow_zero)):
        p.add(where, f"must be {'>= 0' if allow_zero else '> 0'}; got {v:g}", key)
        return None
    return v


def _integer(p, where, value, key, minimum=None):
    """An integer (not a float such as 10.0 or 10.7, not a boolean), optionally >= minimum; None if invalid."""
    if isinstance(value, bool) or not isinstance(value, int):
        p.add(where, f"must be an integer{f' >= {minimum}' if minimum is not None else ''}; got {_show(value)}", key)
        return None
    if minimum is not None and value < minimum:
        p.add(where, f"must be an integer >= {minimum}; got {value}", key)
        return None
    return value


def _string(p, where, value, key, choices=None):
    if not isinstance(value, str):
        p.add(where, f"must be a string{' (one of ' + ', '.join(choices) + ')' if choices else ''}; got {_show(value)}",
              key)
        return None
    if choices is not None and value not in choices:
        p.add(where, f"must be one of {', '.join(choices)}; got {value!r}", key)
        return None
    return value


def _sign(p, where, value, key):
    """+1 or -1 as an integer (true/false and 1.0 are refused)."""
    if isinstance(value, bool) or not isinstance(value, int) or value not in (1, -1):
        p.add(where, f"must be the integer +1 or -1; got {_show(value)}", key)
        return None
    return value


def _show(value) -> str:
    if isinstance(value, bool):
        return f"{str(value).lower()} (a boolean)"
    if isinstance(value, (dict, list)):
        return f"a {'table' if isinstance(value, dict) else 'list'}"
    return repr(value)


def _unknown_keys(p, where, table, allowed, what="key", key=()):
    """Report every key of ``table`` not in ``allowed`` (listed in the message in the given order)."""
    for k in sorted(set(table) - set(allowed)):
        p.add(f"{where}.{k}" if where else k, f"unknown {what}; allowed: {', '.join(allowed)}", tuple(key) + (k,))


def _table(p, where, value, key):
    if value is None:
        return {}
    if not isinstance(value, dict):
        p.add(where, f"must be a table; got {_show(value)}", key)
        return {}
    return value


def _list(p, where, value, key):
    if value is None:
        return []
    if not isinstance(value, list):
        p.add(where, f"must be a list; got {_show(value)}", key)
        return []
    return value


def read_toml_text(path: str, error=None) -> str:
    """The text of a TOML file (UTF-8): a byte-order mark or invalid UTF-8 is one problem naming the line.

    ``error``: the exception class to raise (``error(path, problems)``), default :class:`ScenarioError`.
    """
    error = error or ScenarioError
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise error(path, [f"cannot read the file: {exc.strerror}"]) from None
    if data.startswith(b"\xef\xbb\xbf"):
        raise error(path, ["line 1: the file starts with a UTF-8 byte-order mark (BOM), which TOML does not allow; "
                           "save it as UTF-8 without BOM"])
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise error(path, [f"line {line}: not valid UTF-8 (byte 0x{data[exc.start]:02x} at offset {exc.start}); TOML "
                           "files must be UTF-8 text"]) from None


def toml_loads(text: str):
    """``tomllib.loads`` that turns nesting too deep for the parser into a TOMLDecodeError (not a RecursionError)."""
    try:
        return tomllib.loads(text)
    except RecursionError:
        raise tomllib.TOMLDecodeError("arrays or tables nested too deeply (more than the parser's recursion "
                                      "limit)") from None
