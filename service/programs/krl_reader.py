"""The lexical reader of KRL text (see :mod:`service.programs.krl` for what is read): the patterns of
declarations, motions and frame settings; aggregates ``{NAME value, ..}`` with the text span of each value;
motion arguments; Status and Turn as written; and the numbers of Cartesian (mm, deg) and axis (deg) targets.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from service.programs.base import ProgramError, frame_from, line_col, mask

CART = ("X", "Y", "Z", "A", "B", "C")
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")
NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
DECL = re.compile(
    r"^[ \t]*(?:DECL[ \t]+)?(?:GLOBAL[ \t]+)?(E6POS|POS|FRAME|E6AXIS|AXIS|FDAT)[ \t]+([A-Za-z_$][\w$]*)[ \t]*=[ \t]*\{",
    re.IGNORECASE | re.MULTILINE,
)
DATA = re.compile(r"^[ \t]*(TOOL_DATA|BASE_DATA)\[[ \t]*(\d+)[ \t]*\][ \t]*=[ \t]*\{", re.IGNORECASE | re.MULTILINE)
MOTION = re.compile(r"^[ \t]*(S?PTP|S?LIN|S?CIRC|PTP_REL|LIN_REL|CIRC_REL)\b", re.IGNORECASE | re.MULTILINE)
SETFRAME = re.compile(r"^[ \t]*\$(TOOL|BASE)[ \t]*=[ \t]*(.*?)[ \t]*$", re.IGNORECASE | re.MULTILINE)
BAS = re.compile(r"^[ \t]*BAS[ \t]*\([ \t]*#(TOOL|BASE)[ \t]*,[ \t]*(\d+)[ \t]*\)", re.IGNORECASE | re.MULTILINE)
FDAT_ACT = re.compile(r"^[ \t]*FDAT_ACT[ \t]*=[ \t]*([A-Za-z_]\w*)[ \t]*$", re.IGNORECASE | re.MULTILINE)
ASSIGN = re.compile(r"^[ \t]*([A-Za-z_]\w*)(?:\.\w+)?[ \t]*=(?!=)", re.MULTILINE)
APPROX = re.compile(r"\s+(C_PTP|C_DIS|C_VEL|C_ORI|C_SPL)\b.*$", re.IGNORECASE | re.DOTALL)


@dataclass
class Item:
    """One ``NAME value`` of a KRL aggregate: upper-case name, the value's text span and text."""

    name: str
    start: int
    end: int
    text: str


@dataclass
class Agg:
    """A KRL aggregate ``{..}`` in one file: its span and items by name."""

    file: str
    start: int
    end: int
    items: dict[str, Item] = field(default_factory=dict)

    def number(self, name: str) -> float | None:
        it = self.items.get(name)
        return float(it.text) if it is not None and NUMBER.fullmatch(it.text) else None


class KrlFile:
    """One file of a KRL program: its name, text, and the text with comments and strings masked (``m``)."""

    def __init__(self, path: str, text: str) -> None:
        self.path, self.text = path, text
        self.m = mask(text, ";", '"')

    def error(self, at: int, message: str) -> ProgramError:
        line, col = line_col(self.text, at)
        return ProgramError(self.path, line, col, message)

    def aggregate(self, i: int) -> Agg:
        """The aggregate whose '{' is at ``i`` (one level: nested aggregates are one item's value)."""
        if not self.m.startswith("{", i):
            raise self.error(i, "expected '{'")
        agg = Agg(self.path, i, i)
        j = i + 1
        while True:
            while j < len(self.m) and self.m[j] in " \t":
                j += 1
            if self.m.startswith("}", j):
                agg.end = j + 1
                return agg
            nm = re.compile(r"[A-Za-z_$][\w$]*(?:\[\])?").match(self.m, j)
            if nm is None:
                raise self.error(j, "expected a component name or '}'")
            name = nm.group().upper()
            j = nm.end()
            while j < len(self.m) and self.m[j] in " \t":
                j += 1
            start, depth = j, 0
            while j < len(self.m) and self.m[j] != "\n":
                ch = self.m[j]
                if ch == "{":
                    depth += 1
                elif ch == "}":
                    if not depth:
                        break
                    depth -= 1
                elif ch == "," and not depth:
                    break
                j += 1
            end = j
            while end > start and self.m[end - 1] in " \t":
                end -= 1
            if j >= len(self.m) or self.m[j] == "\n":
                raise self.error(j, "expected ',' or '}' in the aggregate")
            if end == start:
                raise self.error(start, f"expected a value for {name}")
            agg.items[name] = Item(name, start, end, self.text[start:end])
            if self.m[j] == ",":
                j += 1


def status(text: str) -> int | None:
    """S or T as written: decimal, or ``'B0101'`` / ``'H1F'``."""
    t = text.strip()
    m = re.fullmatch(r"'([BbHh])([0-9A-Fa-f]+)'", t)
    if m:
        try:
            return int(m.group(2), 2 if m.group(1) in "Bb" else 16)
        except ValueError:
            return None
    return int(t) if re.fullmatch(r"\d+", t) else None


def status_text(value: int, like: str) -> str:
    """S or T in the notation of ``like`` (the original text): decimal, or binary/hex with as many digits."""
    t = like.strip()
    m = re.fullmatch(r"'([BbHh])([0-9A-Fa-f]+)'", t)
    if m:
        digits = len(m.group(2))
        body = format(value, "b" if m.group(1) in "Bb" else "X").rjust(digits, "0")
        return f"'{m.group(1)}{body}'"
    return str(value)


@dataclass
class Decl:
    """A declaration ``[DECL] KIND NAME = {..}``: upper-case kind, the name as written, its aggregate."""

    kind: str  # E6POS POS FRAME E6AXIS AXIS FDAT
    name: str
    agg: Agg


def _numbers(f: KrlFile, agg: Agg, keys: Sequence[str], what: str, constant: bool) -> list[float] | None:
    """The values of ``keys`` in an aggregate, all finite; None when one is an expression (an error where only
    constants may stand: ``constant``, a declaration's initial value)."""
    if any(k not in agg.items for k in keys):
        raise f.error(agg.start, f"expected {', '.join(keys)} in the {what}")
    vals = [agg.number(k) for k in keys]
    if any(v is None for v in vals):
        if constant:
            k = next(k for k, v in zip(keys, vals, strict=True) if v is None)
            raise f.error(agg.items[k].start, f"expected a number for {k}, got {agg.items[k].text!r}"[:200])
        return None
    if not np.all(np.isfinite(vals)):
        raise f.error(agg.start, "expected finite numbers")
    return vals  # type: ignore[return-value]


def cartesian_target(f: KrlFile, agg: Agg, constant: bool = False) -> tuple[np.ndarray, list[float]] | None:
    """The pose (4x4, mm) and [A, B, C] (deg) of an aggregate; None when a component is an expression (an
    error where only constants may stand: ``constant``, a declaration's initial value)."""
    vals = _numbers(f, agg, CART, "target", constant)
    return None if vals is None else (frame_from(vals[:3], vals[5:2:-1]), vals[3:])


def axis_target(f: KrlFile, agg: Agg, n: int, constant: bool = False) -> np.ndarray | None:
    """The first ``n`` axes (rad) of an axis target (deg); None when one is an expression (an error where only
    constants may stand: ``constant``)."""
    vals = _numbers(f, agg, AXES[:n], "axis target", constant)
    return None if vals is None else np.radians(vals)


def split_args(f: KrlFile, start: int, end: int) -> list[tuple[int, int]]:
    """Spans of the comma-separated arguments in [start, end) (braces skipped), whitespace trimmed; [] for none."""
    out, depth, s = [], 0, start
    for i in range(start, end + 1):
        ch = f.m[i] if i < end else ""
        if ch in ("{", "(", "["):
            depth += 1
        elif ch in ("}", ")", "]"):
            depth -= 1
        if i == end or (ch == "," and depth <= 0):
            a, b = s, i
            while a < b and f.m[a].isspace():
                a += 1
            while b > a and f.m[b - 1].isspace():
                b -= 1
            out.append((a, b))
            s = i + 1
    return [] if len(out) == 1 and out[0][0] == out[0][1] else out
