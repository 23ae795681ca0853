"""Typed device errors, shared by every driver and the simulator.

The tree, so a caller can catch as narrowly or as broadly as it needs::

    DeviceError
    +-- DeviceTimeout (also a TimeoutError)
    +-- RobotError
    |   +-- ProtectiveStop      the controller stopped for safety; needs a reset
    |   +-- EmergencyStop       the e-stop circuit is open
    |   +-- MotionRejected      nothing moved: a bad target or speed, or the robot can't move now
    |   +-- MotionStopped       stop() ended the move before it reached the target
    |   +-- RobotTimeout        (also a DeviceTimeout)
    |   +-- Disconnected        no link to the controller, or it was lost
    +-- TrackerError
        +-- BeamBroken          no reflector in the beam; the point was not measured
        +-- NotReady            not connected, busy, or warming up
        +-- TrackerTimeout      (also a DeviceTimeout): connect or close took too long
            +-- MeasurementTimeout
"""

from __future__ import annotations


class DeviceError(Exception):
    """Anything a device adapter raises on purpose."""


class DeviceTimeout(DeviceError, TimeoutError):
    """A device call did not finish within its timeout."""


class RobotError(DeviceError):
    """A robot controller error."""


class ProtectiveStop(RobotError):
    """The controller is in a protective stop; nothing moves until it is reset."""


class EmergencyStop(RobotError):
    """The emergency-stop circuit is open."""


class MotionRejected(RobotError):
    """The move was refused before any motion: a non-finite, wrong-length or out-of-limit target,
    a bad speed, or a state that forbids motion. ``joint`` is the 0-based joint index if one is to
    blame."""

    def __init__(self, message: str, joint: int | None = None) -> None:
        super().__init__(message)
        self.joint = joint


class MotionStopped(RobotError):
    """``stop()`` (or ``close()``) ended the move before the robot reached its target."""


class RobotTimeout(RobotError, DeviceTimeout):
    """A robot call did not finish in time. If it was a move, the driver has commanded a stop."""


class Disconnected(RobotError):
    """The robot is not connected, or the link was lost (after a move: see ``RobotState.UNVERIFIED``)."""


class TrackerError(DeviceError):
    """A tracker (or any 3-D point instrument) error."""


class BeamBroken(TrackerError):
    """The beam does not reach the reflector (out of its acceptance cone, or blocked)."""


class NotReady(TrackerError):
    """The instrument cannot measure now: not connected, busy with another call, or warming up."""


class TrackerTimeout(TrackerError, DeviceTimeout):
    """A tracker call did not finish in time."""


class MeasurementTimeout(TrackerTimeout):
    """``measure()`` did not return a point in time."""
