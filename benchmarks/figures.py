"""Shared by the benchmarks: write a figures dictionary as JSON (numpy values converted); the
evaluations and wall time per phase of a calibration's ``doe.csv``."""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import csv
import json
from pathlib import Path


def phase_walls(doe_csv) -> dict:
    """Evaluations, failures and their summed wall time (s) per phase of a calibration's ``doe.csv``."""
    phases: dict = {}
    with open(doe_csv, newline="") as handle:
        for row in csv.DictReader(handle):
            entry = phases.setdefault(row["phase"], {"evaluations": 0, "wall_s_sum": 0.0, "failed": 0})
            entry["evaluations"] += 1
            entry["wall_s_sum"] += float(row["wall_s"] or 0.0)
            entry["failed"] += row["status"] != "ok"
    return phases


def design_and_refinement_wall_s(phases: dict, workers: int = 2) -> float:
    """The design's and refinement's evaluations' summed wall time over ``workers`` (s): the
    64 + 30 of issue 5's time target, without the surrogate's own fitting time."""
    return sum(phases.get(p, {}).get("wall_s_sum", 0.0) for p in ("design", "refinement")) / workers


def write_figures(path, figures: dict, echo: bool = True) -> Path:
    """Write ``figures`` to ``path`` (folders made), with the machine's CPU dispatch and BLAS
    threads (``cpu``, ``blas_threads``: what changes last digits), and print it when ``echo``."""
    from kneeflow.provenance import blas_threads, cpu_dispatch, to_jsonable

    figures = {**figures, "cpu": figures.get("cpu", cpu_dispatch()),
               "blas_threads": figures.get("blas_threads", blas_threads())}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_jsonable(figures), indent=2)
    path.write_text(text + "\n")
    if echo:
        print(text)
    return path
