"""The device protocols: what a robot controller and a 3-D point instrument must offer.

Real drivers and the simulator (``sim/``) implement these; the sequencer uses nothing else.
Third parties implement them too, so the rules are spelled out:

- Units are degrees, degrees per second, millimetres and seconds, and every name says which.
- Every call takes ``timeout_s`` (finite, > 0) and never blocks longer than that: on expiry it
  raises the device's typed timeout (:class:`RobotTimeout`, :class:`TrackerTimeout` or
  :class:`MeasurementTimeout`, all ``TimeoutError``). Use :func:`with_timeout` for this.
- Errors are the typed ones of :mod:`drivers.errors`, re-exported here.
- Before any motion a robot driver calls :func:`validate_target` (and :func:`validate_speed`),
  so a NaN, infinite, wrong-length or out-of-limit target never reaches the controller.
- ``state`` is a cheap, synchronous read of the last known state; it never does I/O.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from drivers.errors import (
    BeamBroken,
    DeviceError,
    DeviceTimeout,
    Disconnected,
    EmergencyStop,
    MeasurementTimeout,
    MotionRejected,
    MotionStopped,
    NotReady,
    ProtectiveStop,
    RobotError,
    RobotTimeout,
    TrackerError,
    TrackerTimeout,
)
from drivers.safety import validate_speed, validate_target
from drivers.timeouts import check_timeout, with_timeout

__all__ = [
    "BeamBroken",
    "DeviceError",
    "DeviceTimeout",
    "Disconnected",
    "EmergencyStop",
    "Measurement",
    "MeasurementTimeout",
    "MotionRejected",
    "MotionStopped",
    "NotReady",
    "ProtectiveStop",
    "Robot",
    "RobotError",
    "RobotState",
    "RobotTimeout",
    "Tracker",
    "TrackerError",
    "TrackerState",
    "TrackerTimeout",
    "check_timeout",
    "validate_speed",
    "validate_target",
    "with_timeout",
]


class RobotState(enum.Enum):
    READY = "ready"  # connected, still, position known: may move
    MOVING = "moving"
    PROTECTIVE_STOP = "protective_stop"  # stopped by the controller's safety system; needs a reset
    ESTOP = "estop"  # emergency stop pressed
    DISCONNECTED = "disconnected"
    # The link was lost during a move, so where the robot stopped is unknown. After reconnecting,
    # read joints() before anything else; that read returns the robot to READY.
    UNVERIFIED = "unverified"


class TrackerState(enum.Enum):
    READY = "ready"
    BUSY = "busy"  # a measurement is in progress
    BEAM_BROKEN = "beam_broken"  # the last measurement found no reflector in the beam
    NOT_READY = "not_ready"  # warming up, or otherwise unable to measure yet
    DISCONNECTED = "disconnected"


@dataclass(frozen=True)
class Measurement:
    """One 3-D point in the instrument frame {S}.

    ``timestamp_s`` is on the device's own monotonic clock (seconds). ``sigma_mm`` is the
    instrument's own per-axis standard deviation for this point, or ``None`` if it gives none.
    """

    xyz_mm: tuple[float, float, float]
    timestamp_s: float
    sigma_mm: float | None = None


@runtime_checkable
class Robot(Protocol):
    """A joint-space robot controller (revolute joints, degrees)."""

    @property
    def state(self) -> RobotState: ...

    @property
    def n_joints(self) -> int: ...

    @property
    def joint_limits_deg(self) -> tuple[tuple[float, float], ...]:
        """Per-joint ``(min, max)`` in degrees; :func:`validate_target` checks against these."""
        ...

    async def connect(self, timeout_s: float) -> None:
        """Open the link. The state becomes READY, or UNVERIFIED if a move was cut off."""
        ...

    async def close(self, timeout_s: float) -> None:
        """Stop any motion and close the link. Safe to call in any state, and twice."""
        ...

    async def joints(self, timeout_s: float) -> tuple[float, ...]:
        """The actual joint angles read back from the controller, degrees (not the target)."""
        ...

    async def move_joints(self, target_deg: Sequence[float], speed_deg_s: float, timeout_s: float) -> None:
        """Move in joint space to ``target_deg`` at most at ``speed_deg_s`` per joint; return when
        the robot is in position, or raise. Rejects bad targets with :class:`MotionRejected`
        before anything moves. On timeout or cancellation the driver commands a stop first."""
        ...

    async def stop(self, timeout_s: float) -> None:
        """Stop any motion and return when the robot is still. Works in any state: it raises only
        if the stop itself could not be delivered (e.g. on timeout)."""
        ...


@runtime_checkable
class Tracker(Protocol):
    """A 3-D point instrument (laser tracker, total station) measuring one reflector."""

    @property
    def state(self) -> TrackerState: ...

    async def connect(self, timeout_s: float) -> None: ...

    async def close(self, timeout_s: float) -> None: ...

    async def measure(self, timeout_s: float) -> Measurement:
        """Measure the reflector once. Raises :class:`BeamBroken`, :class:`NotReady` or
        :class:`MeasurementTimeout`; a point is returned only if it was really measured."""
        ...
