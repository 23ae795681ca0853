"""Typed errors raised on bad input, carrying the place they were found."""

from __future__ import annotations


class InputError(ValueError):
    """Bad input data. ``where`` names the sweep, point or field (e.g. ``sweeps[3].points[2]``)."""

    def __init__(self, where: str, message: str) -> None:
        super().__init__(f"{where}: {message}" if where else message)
        self.where = where
        self.message = message
