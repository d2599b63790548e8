"""Benchmarks, run as ``python -m bench.<name>``; each prints a table whose last line is the headline."""

from __future__ import annotations

import json
from pathlib import Path


def write_report(path: Path | None, report: dict) -> None:
    """Write a benchmark's JSON report to ``path`` (``--json``), creating its folder; nothing when None."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2) + "\n")
