"""TOML in, within what Python reads safely: every file rehab-ilc reads and every ``--set`` value.

Python's TOML parser (``tomllib``) descends one call per nested array or inline table, and
fails past a few hundred levels with a RecursionError; the merges, copies and validation
after it recurse as well. It converts integers of any length, and Python refuses those of
more than 4300 digits (``sys.get_int_max_str_digits``) with a ValueError. :func:`loads`
refuses both first, with a :class:`TomlLimitError` that says where (the line, and the key when
the line has one): the nesting is scanned on the text before parsing (strings and comments
skipped) and again on the data (dotted keys and table headers nest without brackets).
:func:`read` also bounds a file's size, so that a wrong path to a large file is an error and not
a parser running for minutes.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# arrays and tables nested deeper than this are refused: no configuration, study, tuning or
# protocol needs more than 6 (a study's base.set value of a Gamma matrix), tomllib fails near 490
MAX_NESTING = 32
_MAX_NAME = 120  # characters of a key shown in a message
# the digits Python converts to an integer (its default of sys.get_int_max_str_digits)
MAX_INT_DIGITS = 4300
# characters of a parse error kept (the rest of a long key path is cut)
MAX_MESSAGE = 300
# bytes of a file read as TOML (configurations, studies, tunings and protocols are a few kB)
MAX_BYTES = 16 * 1024 * 1024

# what the nesting scan steps over: strings (multi-line first) and comments; and the brackets
_TOKENS = re.compile(
    r'"""(?:[^\\]|\\.)*?"""|\'\'\'.*?\'\'\'|"(?:[^"\\\n]|\\.)*"|\'[^\'\n]*\'|#[^\n]*|[\[\]{}]',
    re.S,
)
_LONG_INTEGER = re.compile(r"(?<![\w.])[+-]?(?:\d_?){" + str(MAX_INT_DIGITS + 1) + r",}(?![\w.])")


class TomlLimitError(ValueError):
    """TOML that Python cannot read safely: nested too deep, an integer too long, a file too
    large. The message is both ``where`` and ``what``, on one line (``"where: what"``, or
    ``what`` alone when ``where`` is empty); both are kept as attributes.

    Parameters
    ----------
    what : str
        What is wrong.
    where : str, optional
        Where: ``"line 3 (controller.kp)"``, a dotted key, or ``""``.
    """

    def __init__(self, what: str, where: str = ""):
        super().__init__(f"{where}: {what}" if where else what)
        self.what, self.where = what, where


def _statement(text: str, pos: int) -> str:
    """Where ``pos`` is: its line, and the key of the statement it is in (with its table)."""
    table, start, depth, header = "", 0, 0, False
    for m in _TOKENS.finditer(text, 0, pos):
        tok = m.group()
        if tok in ("[", "{"):
            if depth == 0:
                line_start = text.rfind("\n", 0, m.start()) + 1
                header = tok == "[" and not text[line_start : m.start()].strip()
                start = m.start()
            depth += 1
        elif tok in ("]", "}"):
            depth = max(depth - 1, 0)
            if depth == 0 and header:
                table, header = text[start : m.end()].strip("[] \t"), False
    at = start if depth else pos
    line_start = text.rfind("\n", 0, at) + 1
    head = text[line_start:at]
    key = head.split("=", 1)[0].strip() if "=" in head else ""
    if depth == 0 and not key:
        here = text[line_start : text.find("\n", pos) if "\n" in text[pos:] else len(text)]
        key = here.split("=", 1)[0].strip() if "=" in here else ""
    name = f"{table}.{key}" if table and key else key
    if len(name) > _MAX_NAME:  # a key of thousands of parts: its start names it, a line stays short
        name = name[:_MAX_NAME] + "..."
    line = text.count("\n", 0, pos) + 1
    return f"line {line}" + (f" ({name})" if name else "")


def _too_deep_in_text(text: str) -> int | None:
    """The position of the first bracket past :data:`MAX_NESTING` levels, or None."""
    depth = 0
    for m in _TOKENS.finditer(text):
        tok = m.group()
        if tok in ("[", "{"):
            depth += 1
            if depth > MAX_NESTING:
                return m.start()
        elif tok in ("]", "}"):
            depth = max(depth - 1, 0)
    return None


def _too_deep_in_data(data) -> list | None:
    """The path to the first array or table past :data:`MAX_NESTING` levels below the
    document, or None (walked without recursion)."""
    stack: list[tuple[object, list, int]] = [(data, [], 0)]
    while stack:
        node, path, depth = stack.pop()
        children = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for key, child in children:
            if isinstance(child, (dict, list)):
                if depth + 1 > MAX_NESTING:
                    return [*path, key]
                stack.append((child, [*path, key], depth + 1))
    return None


def dotted(path: list, parts: int = 6) -> str:
    """A key path as a dotted name, cut after ``parts`` parts.

    Parameters
    ----------
    path : list
        The key path: table keys (str) and array indices (int).
    parts : int, optional
        How many parts are shown; past them the name ends ``... (N levels)``.

    Returns
    -------
    str
        The dotted name.
    """
    shown = ".".join(str(p) for p in path[:parts])
    return shown + (f"... ({len(path)} levels)" if len(path) > parts else "")


def nesting_message() -> str:
    """The message of a :class:`TomlLimitError` for nesting past :data:`MAX_NESTING` levels.

    Returns
    -------
    str
        The message, naming the limit.
    """
    return f"arrays and tables may nest at most {MAX_NESTING} levels deep, got a deeper one"


def loads(text: str) -> dict:
    """``tomllib.loads(text)``, refused first where Python cannot read it safely.

    Parameters
    ----------
    text : str
        The TOML document.

    Returns
    -------
    dict
        The parsed document.

    Raises
    ------
    tomllib.TOMLDecodeError
        ``text`` is not TOML.
    TomlLimitError
        It nests arrays or tables more than :data:`MAX_NESTING` levels deep, or holds an
        integer of more than :data:`MAX_INT_DIGITS` digits: the message says where.
    """
    pos = _too_deep_in_text(text)
    if pos is not None:
        raise TomlLimitError(nesting_message(), _statement(text, pos))
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        msg = " ".join(str(err).split())
        if len(msg) <= MAX_MESSAGE:
            raise
        # tomllib names a key declared twice by its whole path: cut, keeping where it is
        tail = msg[msg.rfind(" (at line ") :] if " (at line " in msg else ""
        raise tomllib.TOMLDecodeError(msg[: MAX_MESSAGE - len(tail) - 3] + "..." + tail) from None
    except RecursionError:  # what the scan missed (a bracket it took for a string's): still one line
        raise TomlLimitError(nesting_message()) from None
    except ValueError:  # the only other ValueError tomllib lets through: an integer Python will not convert
        m = _LONG_INTEGER.search(text)
        where = _statement(text, m.start()) if m else ""
        digits = sum(c.isdigit() for c in m.group()) if m else None
        raise TomlLimitError(
            f"integers may have at most {MAX_INT_DIGITS} digits"
            + (f", got one of {digits}" if digits else ", got a longer one"),
            where,
        ) from None
    path = _too_deep_in_data(data)
    if path is not None:
        raise TomlLimitError(nesting_message(), dotted(path))
    return data


def read(path: str | Path) -> dict:
    """The TOML file at ``path`` (UTF-8, at most :data:`MAX_BYTES`), read by :func:`loads`.

    Parameters
    ----------
    path : path-like
        The TOML file.

    Returns
    -------
    dict
        The parsed document.

    Raises
    ------
    OSError
        The file cannot be read.
    UnicodeDecodeError
        It is not UTF-8.
    tomllib.TOMLDecodeError
        It is not TOML.
    TomlLimitError
        It is too large, nested too deep or holds an integer too long (:class:`TomlLimitError`).
    """
    with open(path, "rb") as f:
        raw = f.read(MAX_BYTES + 1)
    if len(raw) > MAX_BYTES:
        raise TomlLimitError(f"a TOML file may hold at most {MAX_BYTES // 2**20} MiB, got a larger one")
    return loads(raw.decode("utf-8"))
