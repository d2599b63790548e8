"""Benchmarks, run as ``python -m bench.<name>``; each prints a table whose last line is the headline."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def write_report(path: Path | None, report: dict) -> None:
    """Write a benchmark's JSON report to ``path`` (``--json``), creating its folder; nothing when None."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2) + "\n")


def models_parser(module: str, doc: str | None, repeats: int) -> argparse.ArgumentParser:
    """The arguments most benches share: ``--models`` (a models root), ``--repeats`` and ``--json``; ``module``
    is the bench's ``__name__`` and ``doc`` its docstring, whose first paragraph describes it."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=(doc or "").split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--repeats", type=int, default=repeats)
    parser.add_argument("--json", type=Path, default=None)
    return parser
