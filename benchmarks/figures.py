"""Shared by the benchmarks: write a figures dictionary as JSON (numpy values converted)."""

from __future__ import annotations

import json
from pathlib import Path


def write_figures(path, figures: dict, echo: bool = True) -> Path:
    """Write ``figures`` to ``path`` (folders made), and print it when ``echo``."""
    from kneeflow.provenance import to_jsonable

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_jsonable(figures), indent=2)
    path.write_text(text + "\n")
    if echo:
        print(text)
    return path
