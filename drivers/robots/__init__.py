"""Robot controller drivers behind :class:`drivers.interfaces.Robot`.

- ``ur``: Universal Robots through ur-rtde 1.6.5 (:mod:`drivers.robots.ur`);
- ``modbus``: any controller with a Modbus TCP register map (:mod:`drivers.robots.modbus`).

:func:`make_robot` builds one from the names a cell config uses::

    [robot]
    driver = "ur"          # or "modbus"
    host = "192.168.0.10"
    port = 502             # modbus only (ur-rtde's ports are fixed)
    map = "cell/map.toml"  # modbus only; default: the shipped example map
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROBOT_DRIVERS = ("ur", "modbus")


def make_robot(
    driver: str,
    host: str,
    *,
    port: int | None = None,
    map: str | Path | None = None,  # noqa: A002 - the cell config's name
    joint_limits_deg: Sequence[Sequence[float]] | None = None,
    **options: Any,
):
    """A robot driver, not yet connected. ``joint_limits_deg`` (e.g. the robot model's) replaces
    the driver's own; ``options`` go to :class:`URSettings` / :class:`ModbusSettings`."""
    limits = None if joint_limits_deg is None else tuple(tuple(float(v) for v in p) for p in joint_limits_deg)
    if driver == "ur":
        from drivers.robots.ur import URRobot, URSettings

        if port is not None:
            raise ValueError("the ur driver takes no port: ur-rtde uses the fixed ports 29999, 30003, 30004")
        if map is not None:
            raise ValueError("the ur driver takes no register map")
        kw = dict(options)
        if limits is not None:
            kw["joint_limits_deg"] = limits
        return URRobot(URSettings(host, **kw))
    if driver == "modbus":
        from drivers.robots.modbus import ModbusRobot, ModbusSettings

        return ModbusRobot(
            ModbusSettings(host, 502 if port is None else int(port), map=map, joint_limits_deg=limits, **options)
        )
    raise ValueError(f"unknown robot driver {driver!r}; expected one of {', '.join(ROBOT_DRIVERS)}")
