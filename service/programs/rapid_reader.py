"""The lexical reader of RAPID text (see :mod:`service.programs.rapid` for what is read): aggregates
``[..]`` with the text span of each value, statements, motion arguments with their ``\\Name:=value`` options,
and the values of robtargets (mm, unit quaternion, configuration data), jointtargets (deg, kept in rad) and
poses.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from metrology.frames import transform
from service.programs.base import ProgramError, line_col, mask, rotation_from

NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
OPENERS = {"[": "]", "(": ")", "{": "}"}


@dataclass
class Node:
    """A RAPID aggregate ``[..]`` (``items``) or one leaf (``items`` None), with its text span."""

    start: int
    end: int
    items: list[Node] | None = None

    def number(self, text: str) -> float | None:
        t = text[self.start : self.end]
        return float(t) if self.items is None and NUMBER.fullmatch(t) else None


class Reader:
    """A RAPID module's text and the text with comments and strings masked (``m``)."""

    def __init__(self, path: str, text: str) -> None:
        self.path, self.text = path, text
        self.m = mask(text, "!")

    def error(self, at: int, message: str) -> ProgramError:
        line, col = line_col(self.text, at)
        return ProgramError(self.path, line, col, message)

    def skip(self, i: int) -> int:
        while i < len(self.m) and self.m[i].isspace():
            i += 1
        return i

    def value(self, i: int, depth: int = 0) -> tuple[Node, int]:
        """The aggregate or leaf starting at ``i`` (whitespace skipped) and the offset after it."""
        i = self.skip(i)
        if depth > 16:
            raise self.error(i, "expected at most 16 levels of nested aggregates")
        if i < len(self.m) and self.m[i] == "[":
            start, items = i, []
            i = self.skip(i + 1)
            if i < len(self.m) and self.m[i] == "]":
                return Node(start, i + 1, items), i + 1
            while True:
                node, i = self.value(i, depth + 1)
                items.append(node)
                i = self.skip(i)
                if i < len(self.m) and self.m[i] == ",":
                    i += 1
                    continue
                if i < len(self.m) and self.m[i] == "]":
                    return Node(start, i + 1, items), i + 1
                raise self.error(min(i, len(self.m)), "expected ',' or ']' in an aggregate")
        start, depth = i, []
        while i < len(self.m):
            ch = self.m[i]
            if ch in OPENERS:
                depth.append(OPENERS[ch])
            elif depth and ch == depth[-1]:
                depth.pop()
            elif not depth and ch in ",];":
                break
            elif ch in ")}":
                raise self.error(i, f"expected a value, got {ch!r}")
            i += 1
        end = i
        while end > start and self.m[end - 1].isspace():
            end -= 1
        if end == start:
            raise self.error(start, "expected a value")
        return Node(start, end), i

    def statement_end(self, i: int) -> int:
        """Offset of the ';' ending the statement that continues at ``i`` (brackets skipped)."""
        depth: list[str] = []
        while i < len(self.m):
            ch = self.m[i]
            if ch in OPENERS:
                depth.append(OPENERS[ch])
            elif depth and ch == depth[-1]:
                depth.pop()
            elif ch == ";" and not depth:
                return i
            i += 1
        raise self.error(len(self.m), "expected ';' at the end of the statement")

    def numbers(self, node: Node, count: int, what: str) -> list[float] | None:
        """The numbers of an aggregate of ``count`` numbers; None when a leaf is an expression."""
        if node.items is None or len(node.items) != count:
            raise self.error(node.start, f"expected {what} as [{count} numbers]")
        vals = [n.number(self.text) for n in node.items]
        if any(n.items is not None for n in node.items):
            raise self.error(node.start, f"expected {what} as [{count} numbers]")
        return None if any(v is None for v in vals) else vals  # type: ignore[return-value]


@dataclass
class Point:
    """A robtarget or jointtarget literal: its node, values and where it was declared."""

    node: Node
    kind: str  # robtarget | jointtarget
    values: dict
    name: str | None = None


def pose(trans: list[float], quat: list[float]) -> np.ndarray:
    """4x4 pose (mm) from a position (mm) and a quaternion [q1, q2, q3, q4] (q1 the scalar part)."""
    return transform(rotation_from("quaternion", np.array(quat)), np.array(trans))


def robtarget(r: Reader, node: Node) -> dict | None:
    """``trans`` (mm), ``rot`` (quaternion) and ``conf`` of a robtarget; None when a number is an expression."""
    if node.items is None or len(node.items) != 4:
        raise r.error(node.start, "expected a robtarget [[x,y,z],[q1,q2,q3,q4],[cf1,cf4,cf6,cfx],[eax_a..eax_f]]")
    trans = r.numbers(node.items[0], 3, "trans")
    rot = r.numbers(node.items[1], 4, "rot")
    conf = r.numbers(node.items[2], 4, "robconf")
    r.numbers(node.items[3], 6, "extax")
    if trans is None or rot is None or conf is None:
        return None
    if not np.all(np.isfinite(trans + rot)) or not np.linalg.norm(rot) > 0:
        raise r.error(node.items[1].start, "expected finite numbers and a quaternion of non-zero length")
    if any(c != int(c) for c in conf):
        raise r.error(node.items[2].start, "expected whole numbers in robconf")
    return {"trans": trans, "rot": rot, "conf": [int(c) for c in conf]}


def jointtarget(r: Reader, node: Node, n_joints: int) -> dict | None:
    """``joints`` (rad, the first ``n_joints`` of robax, deg) of a jointtarget; None when one is an expression."""
    if node.items is None or len(node.items) != 2:
        raise r.error(node.start, "expected a jointtarget [[rax_1..rax_6],[eax_a..eax_f]]")
    rax = r.numbers(node.items[0], 6, "robax")
    r.numbers(node.items[1], 6, "extax")
    if rax is None:
        return None
    if not np.all(np.isfinite(rax)):
        raise r.error(node.items[0].start, "expected finite joint angles")
    return {"joints": np.radians(rax[:n_joints])}


def frame_of(r: Reader, node: Node, what: str) -> np.ndarray | None:
    """A pose aggregate [[x,y,z],[q1..q4]] (mm, quaternion)."""
    if node.items is None or len(node.items) != 2:
        raise r.error(node.start, f"expected {what} as [[x,y,z],[q1,q2,q3,q4]]")
    trans = r.numbers(node.items[0], 3, f"{what}.trans")
    rot = r.numbers(node.items[1], 4, f"{what}.rot")
    if trans is None or rot is None:
        return None
    if not np.all(np.isfinite(trans + rot)) or not np.linalg.norm(rot) > 0:
        raise r.error(node.start, f"expected finite numbers and a quaternion of non-zero length in {what}")
    return pose(trans, rot)


def boolean(r: Reader, node: Node) -> bool | None:
    """A ``TRUE``/``FALSE`` leaf; None for anything else."""
    t = r.text[node.start : node.end].strip().upper()
    return {"TRUE": True, "FALSE": False}.get(t)


def _top_level(r: Reader, start: int, end: int, sep: str) -> list[int]:
    """Positions of ``sep`` in [start, end) outside brackets."""
    out, depth = [], []
    for i in range(start, end):
        ch = r.m[i]
        if ch in OPENERS:
            depth.append(OPENERS[ch])
        elif depth and ch == depth[-1]:
            depth.pop()
        elif ch == sep and not depth:
            out.append(i)
    return out


def split_args(r: Reader, start: int, end: int) -> list[tuple[int, int]]:
    """Spans of the comma-separated arguments in [start, end) (brackets skipped)."""
    cuts = _top_level(r, start, end, ",")
    return list(zip([start] + [c + 1 for c in cuts], cuts + [end], strict=True))


def head_and_options(r: Reader, s: int, e: int) -> tuple[tuple[int, int] | None, dict[str, str]]:
    """An argument's positional part (span, None if the argument is only switches) and its ``\\Name:=value``
    options (lower-case names)."""
    cut = _top_level(r, s, e, "\\")
    head_end = cut[0] if cut else e
    hs, he = s, head_end
    while hs < he and r.m[hs].isspace():
        hs += 1
    while he > hs and r.m[he - 1].isspace():
        he -= 1
    opts: dict[str, str] = {}
    for k, c in enumerate(cut):
        part = r.text[c + 1 : cut[k + 1] if k + 1 < len(cut) else e]
        name, _, val = part.partition(":=")
        opts[name.strip().lower()] = val.strip()
    return ((hs, he) if he > hs else None), opts
