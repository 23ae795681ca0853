"""Regenerate the example files shipped in service/examples/ from the independent generator.

Run: python tests/make_examples.py  (seeded; the files are committed).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import simdata

OUT = Path(__file__).resolve().parents[1] / "service" / "examples"


def main() -> None:
    rng = np.random.default_rng(2026)
    true = simdata.perturbed(simdata.ha06(), rng)
    docs = {
        "ha06_sweeps.json": simdata.sweeps_document(true, simdata.configurations(rng, 56), rng, prefix="Q1"),
        "ha06_validation.json": simdata.sweeps_document(true, simdata.configurations(rng, 56), rng, prefix="Q2"),
    }
    docs["ha06_joints.json"] = {
        "format": "arcpose.joints/1",
        "joints_deg": np.round(simdata.configurations(rng, 5), 3).tolist(),
    }
    OUT.mkdir(parents=True, exist_ok=True)
    for name, doc in docs.items():
        (OUT / name).write_text(json.dumps(doc, indent=1) + "\n")
        print("wrote", OUT / name)


if __name__ == "__main__":
    main()
