"""Tracker-driver errors beyond those of :mod:`drivers.errors`, each a subclass of one there.

- :class:`TrackerLinkLost` (a :class:`NotReady`): the link to the instrument could not be opened
  or broke. The driver reopens it on the next call, so a caller that retries on ``NotReady``
  (as the sequencer does) rides over a dropped connection.
- :class:`TrackerProtocolError` (a :class:`TrackerError`): the instrument sent bytes that are not
  its protocol (garbage, a wrong baud rate, the wrong port). The link is closed; the next call
  reopens it. Not retried by the sequencer: it usually means a set-up mistake.
- :class:`TrackerCommandError` (a :class:`TrackerError`): the instrument refused a command with a
  status code that is neither a beam break nor "not ready"; ``code`` and ``code_name`` say which.
"""

from __future__ import annotations

from drivers.errors import NotReady, TrackerError


class TrackerLinkLost(NotReady):
    """No link to the instrument: it could not be opened, or it broke."""


class TrackerProtocolError(TrackerError):
    """The instrument's bytes do not follow its protocol."""


class TrackerCommandError(TrackerError):
    """The instrument answered a command with an error status."""

    def __init__(self, message: str, code: int, code_name: str = "") -> None:
        super().__init__(message)
        self.code = code
        self.code_name = code_name
