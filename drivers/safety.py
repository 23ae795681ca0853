"""Checks every driver (and the simulator) runs before it commands any motion.

Pure functions of their arguments: no I/O, no state. They raise :class:`MotionRejected`, whose
message names the joint and the value, and return the cleaned-up value on success.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

from drivers.errors import MotionRejected

LIMIT_TOLERANCE_DEG = 1e-9  # absorbs deg -> rad -> deg round trips of a limit, nothing more


def _real(v: object) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def validate_limits(limits_deg: Sequence[Sequence[float]]) -> tuple[tuple[float, float], ...]:
    """Per-joint ``(min, max)`` limits as floats; ``ValueError`` if they are not finite with min < max."""
    out = []
    for j, pair in enumerate(limits_deg):
        try:
            lo, hi = (float(x) for x in pair)
        except OverflowError:
            raise ValueError(f"joint {j + 1} limits are out of range") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"joint {j + 1} limits [{lo}, {hi}] deg must be finite with min < max")
        out.append((lo, hi))
    if not out:
        raise ValueError("a robot needs at least one joint")
    return tuple(out)


def validate_target(target_deg: Sequence[float], limits_deg: Sequence[Sequence[float]]) -> tuple[float, ...]:
    """The joint target (deg) as a tuple of floats, or :class:`MotionRejected` if it is not a
    sequence of one real number per joint, any value is NaN or infinite, or any is outside its
    joint's ``(min, max)`` (inclusive)."""
    limits = validate_limits(limits_deg)
    if isinstance(target_deg, (str, bytes)) or not hasattr(target_deg, "__len__"):
        raise MotionRejected(f"target must be a sequence of {len(limits)} joint angles, got {target_deg!r}")
    if len(target_deg) != len(limits):
        raise MotionRejected(f"target has {len(target_deg)} joint angles, the robot has {len(limits)}")
    out = []
    for j, v in enumerate(target_deg):
        if not _real(v):
            raise MotionRejected(f"joint {j + 1} target {v!r} is not a number", joint=j)
        x = float(v)
        if not math.isfinite(x):
            raise MotionRejected(f"joint {j + 1} target is {x}", joint=j)
        lo, hi = limits[j]
        if x < lo - LIMIT_TOLERANCE_DEG or x > hi + LIMIT_TOLERANCE_DEG:
            raise MotionRejected(
                f"joint {j + 1} target {x:.4f} deg is outside its limits [{lo:g}, {hi:g}] deg", joint=j
            )
        out.append(min(max(x, lo), hi))
    return tuple(out)


def validate_speed(speed_deg_s: float, max_speed_deg_s: float | None = None) -> float:
    """The joint speed as a float, or :class:`MotionRejected` unless it is finite, above zero and
    at most ``max_speed_deg_s`` (when given)."""
    if not _real(speed_deg_s):
        raise MotionRejected(f"speed {speed_deg_s!r} is not a number")
    v = float(speed_deg_s)
    if not (math.isfinite(v) and v > 0):
        raise MotionRejected(f"speed must be finite and above 0 deg/s, got {v}")
    if max_speed_deg_s is not None and v > max_speed_deg_s:
        raise MotionRejected(f"speed {v:g} deg/s is above the robot's maximum {max_speed_deg_s:g} deg/s")
    return v
