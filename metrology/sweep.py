"""Sweeps of the last joint and the checks every sweep must pass before it is used.

A sweep is m >= 3 points: the joint angles read back at each point (rad) and the target
position measured in {S} (mm). Its configuration is the joint vector of its first point.
The tolerances are user-facing settings, so they are kept in degrees and millimetres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from metrology.arcfit import ArcFits
from metrology.errors import InputError
from metrology.frames import Array

MIN_POINTS = 3


@dataclass(frozen=True)
class Sweep:
    """One sweep: ``joints`` (m, n) rad as read back, ``xyz`` (m, 3) mm in {S}."""

    id: str
    joints: Array
    xyz: Array

    @property
    def configuration(self) -> Array:
        return self.joints[0]


@dataclass(frozen=True)
class SweepTolerances:
    """Documented limits of a good sweep.

    - ``still_deg``: how far any other joint may drift from its first-point value. Encoder noise
      of about 0.001 deg is far below the default.
    - ``min_step_deg``: every step of the last joint must move at least this much, all in the
      same direction.
    - ``max_plane_rms_mm`` / ``max_circle_rms_mm``: RMS distance of the points from the fitted
      plane, and RMS radial deviation within it.
    - ``max_step_error_deg``: fitted angle of each point about the axis against the read-back one.
    """

    still_deg: float = 0.02
    min_step_deg: float = 0.5
    max_plane_rms_mm: float = 0.25
    max_circle_rms_mm: float = 0.25
    max_step_error_deg: float = 0.25


def check_motion(sweep: Sweep, tol: SweepTolerances, where: str) -> None:
    """Raise :class:`InputError` unless only the last joint moves, monotonically, in this sweep."""
    q = sweep.joints
    if q.shape[0] < MIN_POINTS:
        raise InputError(f"{where}.points", f"has {q.shape[0]} points; a sweep needs at least {MIN_POINTS}")
    drift = np.abs(q[:, :-1] - q[:1, :-1])
    if drift.max(initial=0.0) > math.radians(tol.still_deg):
        k, j = np.unravel_index(np.argmax(drift), drift.shape)
        raise InputError(
            f"{where}.points[{k}].joints_deg[{j}]",
            f"joint {j + 1} moved {math.degrees(drift[k, j]):.4f} deg within the sweep "
            f"(only the last joint may move; tolerance {tol.still_deg} deg)",
        )
    steps = np.diff(q[:, -1])
    small = np.abs(steps) < math.radians(tol.min_step_deg)
    if small.any():
        k = int(np.argmax(small)) + 1
        raise InputError(
            f"{where}.points[{k}].joints_deg[{q.shape[1] - 1}]",
            f"the last joint moved {math.degrees(steps[k - 1]):.4f} deg from the previous point "
            f"(each step must be at least {tol.min_step_deg} deg)",
        )
    if not (np.all(steps > 0) or np.all(steps < 0)):
        k = int(np.argmax(np.sign(steps) != np.sign(steps[0]))) + 1
        raise InputError(
            f"{where}.points[{k}].joints_deg[{q.shape[1] - 1}]",
            "the last joint reversed direction within the sweep",
        )
    if abs(q[-1, -1] - q[0, -1]) >= 2 * math.pi:
        raise InputError(f"{where}.points", "the last joint turned a full revolution or more")


def check_fit(fits: ArcFits, i: int, tol: SweepTolerances, where: str) -> None:
    """Raise :class:`InputError` if sweep ``i`` of ``fits`` does not lie on a circle."""
    vals = [fits.position[i], fits.rotation[i], fits.radius[i], fits.rms[i]]
    if not all(np.all(np.isfinite(v)) for v in vals):
        raise InputError(f"{where}.points", "the points do not define a circle (degenerate fit)")
    if fits.plane_rms[i] > tol.max_plane_rms_mm:
        raise InputError(
            f"{where}.points",
            f"the points do not lie on a circle: plane RMS {fits.plane_rms[i]:.4f} mm > {tol.max_plane_rms_mm} mm",
        )
    if fits.circle_rms[i] > tol.max_circle_rms_mm:
        raise InputError(
            f"{where}.points",
            f"the points do not lie on a circle: circle RMS {fits.circle_rms[i]:.4f} mm > {tol.max_circle_rms_mm} mm",
        )
    worst = np.abs(fits.step_error[i])
    if worst.size and worst.max() > math.radians(tol.max_step_error_deg):
        k = int(np.argmax(worst)) + 1
        raise InputError(
            f"{where}.points[{k}]",
            f"the point is {math.degrees(fits.step_error[i][k - 1]):+.4f} deg from its read-back "
            f"joint angle about the fitted axis (tolerance {tol.max_step_error_deg} deg)",
        )
