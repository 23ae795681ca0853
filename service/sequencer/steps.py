"""The step kinds the engine runs, and the plan of one sweep as a sequence of them."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np

StepKind = Literal["move", "settle", "measure", "fit", "checkpoint"]
STEP_KINDS: tuple[StepKind, ...] = ("move", "settle", "measure", "fit", "checkpoint")


@dataclass(frozen=True)
class Step:
    """One small action. ``point`` is the index within the sweep (move/settle/measure)."""

    kind: StepKind
    sweep_id: str
    point: int | None = None
    target_deg: tuple[float, ...] | None = None
    seconds: float = 0.0


def sweep_steps(sweep_id: str, targets_deg: np.ndarray, settle_s: float) -> Iterator[Step]:
    """Move, settle and measure at each point; then fit the sweep; then a checkpoint."""
    for k, target in enumerate(targets_deg):
        yield Step("move", sweep_id, k, tuple(float(v) for v in target))
        yield Step("settle", sweep_id, k, seconds=settle_s)
        yield Step("measure", sweep_id, k)
    yield Step("fit", sweep_id)
    yield Step("checkpoint", sweep_id)
