"""A shortened ``bench/crash.py``: kill -9 a real server 3 times during one simulated job, on
SQLite (and on PostgreSQL with ``-m slow``; the default suite kills a server on PostgreSQL in
``test_durability``; PostgreSQL fails, not skips, when ``CI`` is set and it is not reachable: see
``conftest_db``). After each kill: every acknowledged point is stored, the job is
``interrupted``, the restarted server sends no motion; resumed to the end, the calibration
agrees with an uninterrupted run's within 4 sigma per parameter.

The full run (30 kills on each backend) is ``python bench/crash.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# After the package: bench/service.py must not shadow it (spawned children inherit the path).
sys.path.append(str(Path(__file__).resolve().parents[1] / "bench"))

import crash  # noqa: E402
from conftest_db import PG_SLOW  # noqa: E402
from test_durability import _configs  # noqa: E402

CONFIGS = 10
RTF = 80.0
SIGMAS = 4.0


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The uninterrupted run of the same job (the calibration does not depend on the backend)."""
    work = tmp_path_factory.mktemp("crash-reference")
    return crash.reference_run(work, f"sqlite:///{work / 'ref.sqlite'}", _configs(CONFIGS), RTF)


@PG_SLOW
def test_three_kills_lose_nothing_move_nothing_and_resume_to_the_same_calibration(
    store_url: str, reference: dict, tmp_path: Path
) -> None:
    fig = crash.crash_run(
        tmp_path / "crash",
        store_url,
        _configs(CONFIGS),
        kills=3,
        seed=1,
        rtf=RTF,
        window_s=0.4,
        quiet_s=0.5,
        log=lambda *_: None,
    )
    assert fig["kills"] == 3 and fig["lost"] == 0 and fig["moves_on_restart"] == 0
    assert fig["not_interrupted"] == 0 and fig["acked"] > 0
    z, where = crash.compare(reference["params"], fig["params"])
    assert z <= SIGMAS, f"the resumed calibration differs from the uninterrupted one by {z:.2f} sigma ({where})"
