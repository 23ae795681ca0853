"""ABB RAPID modules (``.mod``, ``.modx``, ``.prg``): ``robtarget`` targets of ``MoveJ``/``MoveL``/``MoveC``,
``jointtarget`` targets of ``MoveAbsJ``, with their ``tooldata`` and ``wobjdata``.

What is read (lexically, in text order; RAPID is case-insensitive; ``!`` starts a comment):

- declarations ``[LOCAL|TASK] CONST|PERS|VAR robtarget|jointtarget|tooldata|wobjdata NAME := [...];``, on one
  line or several;
- a robtarget ``[[x, y, z], [q1, q2, q3, q4], [cf1, cf4, cf6, cfx], [eax_a, .., eax_f]]``: mm, a unit
  quaternion with q1 the scalar part, the configuration data (see :mod:`metrology.controller_conf`) and the
  external axes (kept as written);
- ``tooldata [robhold, [[x, y, z], [q1..q4]], loaddata]``: the TCP in tool0 (a stationary tool, robhold FALSE,
  is not supported); ``wobjdata [robhold, ufprog, ufmec, uframe, oframe]``: targets lie in
  ``uframe * oframe`` (a moving or robot-held work object is not supported); ``tool0``/``wobj0`` are the
  flange and the base frame. A tool or work object not declared in the module comes from ``--tcp`` or
  ``--frame NAME=..``;
- motions ``MoveJ``/``MoveL`` ``ToPoint, Speed, Zone, Tool [\\WObj:=..]``, ``MoveC CirPoint, ToPoint, ..``,
  ``MoveAbsJ ToJointPos, ..``; a point is a declared name or an inline robtarget;
- ``ConfJ \\On|\\Off`` and ``ConfL \\On|\\Off`` (both On at the start): with \\On the controller takes the
  solution the configuration data names; with \\Off the solution nearest the joints it stands at.

Computed at run time, listed and not filtered: ``Offs(..)``, ``RelTool(..)``, ``CRobT(..)`` and any other
expression given as a point, array elements, and robtargets assigned in the routines (``p10 := ..``).

Rewriting replaces the numbers of ``trans`` and ``rot``, and ``robconf`` where the corrected joints change it;
every other byte stays (the external axes too). ``--to joints`` writes ``MoveJ``/``MoveL`` as ``MoveAbsJ`` to
an inline jointtarget (deg) with the point's external axes; ``MoveC`` cannot become joints.
"""

from __future__ import annotations

import re
from functools import partial

import numpy as np

from service.programs.base import Computed, Program, Replacement, Target, fmt, line_col, orientation_of, splice
from service.programs.rapid_reader import (
    Point,
    Reader,
    boolean,
    frame_of,
    head_and_options,
    jointtarget,
    pose,
    robtarget,
    split_args,
)

POS_DECIMALS = 4
QUAT_DECIMALS = 9
DEG_DECIMALS = 6
DECL = re.compile(
    r"^[ \t]*(?:(?:LOCAL|TASK)[ \t]+)?(?:CONST|PERS|VAR)[ \t]+(robtarget|jointtarget|tooldata|wobjdata)[ \t]+"
    r"([A-Za-z]\w*)[ \t]*(\{[^}\n]*\})?",
    re.IGNORECASE | re.MULTILINE,
)
MOTION = re.compile(r"\b(MoveJ|MoveL|MoveC|MoveAbsJ|ConfJ|ConfL)\b", re.IGNORECASE)
ASSIGN = re.compile(r"^[ \t]*([A-Za-z]\w*)(?:\{[^}\n]*\})?(?:\.\w+)*[ \t]*:=", re.MULTILINE)


def parse(
    path: str,
    text: str,
    n_joints: int,
    frames: dict[str, np.ndarray] | None = None,
    tcp: np.ndarray | None = None,
) -> Program:
    """Read a RAPID module (raises :class:`ProgramError` with line and column). ``frames``: work objects not
    declared in the module, by name; ``tcp``: the TCP of every motion (replaces the tooldata)."""
    r = Reader(path, text)
    frames = {k.lower(): v for k, v in (frames or {}).items() if k}
    points: dict[str, Point | None] = {}  # None: declared without a literal value (assigned at run time)
    arrays: set[str] = set()
    tools: dict[str, np.ndarray | str] = {"tool0": np.eye(4)}
    wobjs: dict[str, np.ndarray | str] = {"wobj0": np.eye(4)}
    decl_spans: list[tuple[int, int]] = []
    for m in DECL.finditer(r.m):
        kind, name = m.group(1).lower(), m.group(2).lower()
        i = r.skip(m.end())
        node = None
        if r.m.startswith(":=", i):
            node, i = r.value(i + 2)
        i = r.skip(i)
        if not r.m.startswith(";", i):
            raise r.error(i, "expected ';' after the declaration")
        decl_spans.append((m.start(), i))
        if m.group(3):
            arrays.add(name)
            continue
        if kind in ("robtarget", "jointtarget"):
            if node is None:
                points[name] = None
                continue
            vals = robtarget(r, node) if kind == "robtarget" else jointtarget(r, node, n_joints)
            points[name] = Point(node, kind, vals, m.group(2)) if vals is not None else None
        elif kind == "tooldata" and node is not None:
            if node.items is None or len(node.items) != 3:
                raise r.error(node.start, "expected tooldata [robhold, [[x,y,z],[q1..q4]], loaddata]")
            hold = boolean(r, node.items[0])
            f = frame_of(r, node.items[1], "tframe")
            tools[name] = f if hold and f is not None else "a stationary tool" if hold is False else "a computed tool"
        elif kind == "wobjdata" and node is not None:
            if node.items is None or len(node.items) != 5:
                raise r.error(node.start, "expected wobjdata [robhold, ufprog, ufmec, uframe, oframe]")
            hold, fixed = boolean(r, node.items[0]), boolean(r, node.items[1])
            uf, of = frame_of(r, node.items[3], "uframe"), frame_of(r, node.items[4], "oframe")
            if hold is not False:
                wobjs[name] = "a work object held by the robot"
            elif fixed is not True:
                wobjs[name] = "a work object moved by a mechanical unit"
            elif uf is None or of is None:
                wobjs[name] = "a computed work object"
            else:
                wobjs[name] = uf @ of
    assigned: dict[str, int] = {}
    for m in ASSIGN.finditer(r.m):
        if not any(s <= m.start() < e for s, e in decl_spans):
            assigned.setdefault(m.group(1).lower(), line_col(text, m.start())[0])

    targets: list[Target] = []
    computed: list[Computed] = []
    conf_on = {"movej": True, "movel": True, "movec": True}
    start_joints = None
    seen_pose = False
    for m in MOTION.finditer(r.m):
        if any(s <= m.start() < e for s, e in decl_spans):
            continue
        instr = m.group(1).lower()
        end = r.statement_end(m.end())
        line, col = line_col(text, m.start())
        if instr in ("confj", "confl"):
            _, opts = head_and_options(r, m.end(), end)
            on = "on" in opts or "off" not in opts
            if instr == "confj":
                conf_on["movej"] = on
            else:
                conf_on["movel"] = conf_on["movec"] = on
            continue
        args = [head_and_options(r, s, e) for s, e in split_args(r, m.end(), end)]
        pos = [h for h, _ in args if h is not None]
        opts = {k: v for _, o in args for k, v in o.items()}
        n_points = 2 if instr == "movec" else 1
        if len(pos) < n_points + 3:
            what = "CirPoint, ToPoint" if instr == "movec" else "ToJointPos" if instr == "moveabsj" else "ToPoint"
            raise r.error(m.start(), f"expected {m.group(1)} {what}, Speed, Zone, Tool")
        tool_name = text[pos[n_points + 2][0] : pos[n_points + 2][1]].strip().lower()
        wobj_name = opts.get("wobj", "wobj0").strip().lower()
        for k in range(n_points):
            hs, he = pos[k]
            head = text[hs:he]
            hline, hcol = line_col(text, hs)
            point: Point | None
            if r.m[hs] == "[":
                node, _ = r.value(hs)
                kind = "jointtarget" if instr == "moveabsj" else "robtarget"
                vals = robtarget(r, node) if kind == "robtarget" else jointtarget(r, node, n_joints)
                if vals is None:
                    computed.append(Computed(hline, hcol, head[:60], "an expression inside the target"))
                    continue
                point = Point(node, kind, vals)
            elif re.fullmatch(r"[A-Za-z]\w*", head):
                key = head.lower()
                if key in assigned:
                    computed.append(Computed(hline, hcol, head, f"assigned at line {assigned[key]}"))
                    continue
                if key not in points:
                    reason = "an array" if key in arrays else "not declared in this module"
                    computed.append(Computed(hline, hcol, head, reason))
                    continue
                point = points[key]
                if point is None:
                    computed.append(Computed(hline, hcol, head, "declared without a value"))
                    continue
            else:
                fn = re.match(r"[A-Za-z]\w*", head)
                reason = f"{fn.group()}(..)" if fn else "an expression"
                if re.fullmatch(r"[A-Za-z]\w*\{.*\}", head, re.DOTALL):
                    reason = "an array element"
                computed.append(Computed(hline, hcol, head[:60], reason))
                continue
            want_kind = "jointtarget" if instr == "moveabsj" else "robtarget"
            if point.kind != want_kind:
                raise r.error(hs, f"expected a {want_kind} for {m.group(1)}, got a {point.kind}")
            extra = {"node": point.node, "name_span": (m.start(), m.end()), "head_span": (hs, he), "decl": point.name}
            span = (point.node.start, point.node.end)
            target = partial(Target, len(targets), point.name or head[:40], m.group(1), hline, hcol, span)
            if point.kind == "jointtarget":
                if not seen_pose and start_joints is None:
                    start_joints = point.values["joints"]
                targets.append(target("joints", joints=point.values["joints"], extra=extra))
                continue
            seen_pose = True
            frame = _lookup(r, wobjs, frames, wobj_name, "wobjdata", m.start(), "--frame")
            tool = tcp if tcp is not None else _lookup(r, tools, {}, tool_name, "tooldata", m.start(), "--tcp")
            if isinstance(frame, str) or isinstance(tool, str):
                computed.append(Computed(hline, hcol, head[:60], frame if isinstance(frame, str) else tool))
                continue
            v = point.values
            extra["rot"] = v["rot"]
            extra["conf_given"] = v["conf"]
            extra["conf"] = v["conf"]
            extra["conf_check"] = conf_on[instr]
            extra["extax"] = text[point.node.items[3].start : point.node.items[3].end]
            extra["point"] = k if instr == "movec" else None
            targets.append(target("pose", pose(v["trans"], v["rot"]), frame, tool, extra=extra))
    return Program(path, text, "rapid", targets, computed, "conf", start_joints, scheme="abb")


def _lookup(r: Reader, known: dict, given: dict, name: str, what: str, at: int, option: str) -> np.ndarray | str:
    if name in known:
        return known[name]
    if name in given:
        return given[name]
    raise r.error(at, f"expected {what} {name!r} declared in the module (or {option})")


def write(prog: Program, reps: dict[int, Replacement]) -> tuple[str, list[str]]:
    """Rewrite robtarget numbers (Cartesian) or motions (joints); a point used by several motions is written
    once, and refused when they would need different corrections."""
    edits: dict[tuple[int, int], str] = {}
    changes: list[str] = []

    def put(span: tuple[int, int], new: str, t: Target) -> None:
        if span in edits and edits[span] != new:
            raise ValueError(f"{prog.path}:{t.line}: {t.label} would need two different corrections")
        edits[span] = new

    text = prog.text
    for t in prog.targets:
        rep = reps.get(t.index)
        if rep is None:
            continue
        node = t.extra["node"]
        if rep.joints is not None:
            rax = ",".join(fmt(float(v), DEG_DECIMALS) for v in np.degrees(rep.joints))
            if t.kind == "joints":
                items = node.items[0].items
                for item, v in zip(items, np.degrees(rep.joints), strict=False):
                    put((item.start, item.end), fmt(float(v), DEG_DECIMALS, text[item.start : item.end]), t)
                continue
            if t.extra["point"] is not None:
                raise ValueError(f"{prog.path}:{t.line}: MoveC cannot be written as joint targets")
            put(t.extra["head_span"], f"[[{rax}],{t.extra['extax']}]", t)
            put(t.extra["name_span"], "MoveAbsJ", t)
            kind = "a line" if t.instruction.lower() == "movel" else "the joint interpolation of MoveJ"
            changes.append(
                f"{prog.path}:{t.line}: {t.instruction} {t.label} -> MoveAbsJ (the path is no longer {kind})"
            )
            continue
        trans, rot, conf = node.items[0].items, node.items[1].items, node.items[2].items
        q = orientation_of("quaternion", rep.pose[:3, :3], np.array(t.extra["rot"]))
        for item, v in zip(trans, rep.pose[:3, 3], strict=True):
            put((item.start, item.end), fmt(float(v), POS_DECIMALS, text[item.start : item.end]), t)
        for item, v in zip(rot, q, strict=True):
            put((item.start, item.end), fmt(float(v), QUAT_DECIMALS, text[item.start : item.end]), t)
        if rep.conf is not None:
            for item, a, b in zip(conf, t.extra["conf_given"], rep.conf, strict=True):
                if a != b:
                    put((item.start, item.end), str(int(b)), t)
    return splice(text, [(s, e, v) for (s, e), v in edits.items()]), changes
