"""Readable text tables of calibration results (mm and degrees)."""

from __future__ import annotations

from typing import Any


def statistics_table(stats: dict[str, Any]) -> str:
    sets = [k for k in ("calibration", "validation") if k in stats]
    head = "".join(f"{k + ' (n=' + str(stats[k]['before']['n']) + ')':>26}" for k in sets)
    sub = "".join(f"{'before':>13}{'after':>13}" for _ in sets)
    rows = [f"{'':24}{head}", f"{'':24}{sub}"]

    def line(label: str, get) -> str:
        cells = "".join(f"{get(stats[k]['before']):13.5f}{get(stats[k]['after']):13.5f}" for k in sets)
        return f"{label:24}{cells}"

    for q in ("mean", "std", "max"):
        rows.append(line(f"position {q} [mm]", lambda s, q=q: s["position_mm"][q]))
    for ax in "xyz":
        for q in ("mean", "std", "max"):
            rows.append(line(f"euler {ax} {q} [deg]", lambda s, ax=ax, q=q: s["euler_deg"][ax][q]))
    for q in ("mean", "max"):
        rows.append(line(f"angle {q} [deg]", lambda s, q=q: s["angle_deg"][q]))
    return "\n".join(rows)


def parameter_table(report: dict[str, Any]) -> str:
    rows = [f"{'parameter':14}{'unit':>5}{'nominal':>14}{'calibrated':>14}{'change':>12}{'sigma':>11}"]
    for p in report["parameters"]:
        rows.append(
            f"{p['name']:14}{p['unit']:>5}{p['nominal']:14.5f}{p['calibrated']:14.5f}"
            f"{p['calibrated'] - p['nominal']:+12.5f}{p['sigma']:11.5f}"
        )
    return "\n".join(rows)
