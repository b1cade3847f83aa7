"""Shared helpers of the benchmarks: machine description and the JSON result file."""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    return {
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }


def write_result(name: str, metrics: dict, params: dict | None = None) -> Path:
    """Write ``bench/results/NAME.json`` as ``{"bench", "machine", "metrics", "params"}``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    doc = {"bench": name, "machine": machine(), "metrics": metrics, "params": params or {}}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path
