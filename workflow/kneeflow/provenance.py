"""Provenance and safe output writing shared by every stage.

Every JSON/YAML output carries the package version, the config values the stage
used and the SHA-256 of its input files (DESIGN.md, Conventions). Outputs are
written to a temporary sibling and renamed into place, so a failed run never
leaves a partial file that looks complete.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from . import __version__


def sha256_file(path: str | os.PathLike, chunk_bytes: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(chunk_bytes), b""):
            digest.update(chunk)
    return digest.hexdigest()


def cpu_dispatch() -> dict:
    """The machine and numpy's active run-time CPU dispatch targets (the ones that change the last
    digits of results between machines; ``kneeflow.PORTABLE_NUMPY_DISPATCH``)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
        active = [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]
    except ImportError:                     # a numpy without these attributes
        active = None
    return {"machine": platform.machine(), "numpy_dispatch_active": active,
            "NPY_DISABLE_CPU_FEATURES": os.environ.get("NPY_DISABLE_CPU_FEATURES")}


def blas_threads() -> dict[str, int]:
    """Thread count of each BLAS library loaded (``{"openblas": 1}``): it changes the last digits
    of results (``kneeflow`` gives BLAS one thread unless the user set a count)."""
    from threadpoolctl import threadpool_info

    return {info["internal_api"]: info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"}


def provenance(config: Mapping[str, Any] | None = None,
               inputs: Mapping[str, str | os.PathLike | None] | None = None) -> dict:
    """The provenance block: package version, config used, input checksums."""
    files = {}
    for name, path in (inputs or {}).items():
        if path is None:
            continue
        files[name] = {"path": str(path), "sha256": sha256_file(path)}
    return {
        "kneeflow_version": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpu": cpu_dispatch(),
        "blas_threads": blas_threads(),
        "config": to_jsonable(dict(config or {})),
        "inputs": files,
    }


def to_jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays and paths (recursively) into JSON types."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, os.PathLike):
        return str(value)
    return value


def write_json(path: str | os.PathLike, payload: Mapping[str, Any]) -> Path:
    """Write JSON atomically (temporary name, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as handle:
        json.dump(to_jsonable(payload), handle, indent=2, sort_keys=False)
        handle.write("\n")
    os.replace(tmp, path)
    return path


@contextlib.contextmanager
def staged_directory(final_dir: str | os.PathLike, subdirs: tuple[str, ...] = (),
                     owned: tuple[str, ...] = ()) -> Iterator[Path]:
    """Yield a temporary directory whose contents are moved into ``final_dir`` on success.

    Every file written is moved into place (``subdirs`` are created in the temporary directory
    beforehand), replacing its previous version. ``owned``: glob patterns (relative to
    ``final_dir``) of the stage's own outputs that a run may or may not write (e.g.
    ``stress/*.vtu`` of finite-element contact, ``pressure/*.ply`` of the chosen frames): those
    an earlier run left and this one did not write are removed on success, so an earlier run's
    files never sit beside this one's as if they belonged to it. Nothing else in ``final_dir``
    is touched. On any exception the temporary directory is removed and ``final_dir`` is left as
    it was, so no partial output ever looks complete and nothing the user had is touched.
    """
    final_dir = Path(final_dir)
    final_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".staging-", dir=final_dir))
    try:
        for sub in subdirs:
            (tmp / sub).mkdir(parents=True, exist_ok=True)
        yield tmp
        written = {p.relative_to(tmp) for p in tmp.rglob("*") if p.is_file()}
        for pattern in owned:
            for stale in final_dir.glob(pattern):
                if stale.is_file() and stale.relative_to(final_dir) not in written:
                    stale.unlink()
        for entry in sorted(tmp.iterdir()):
            target = final_dir / entry.name
            if entry.is_dir():
                for item in sorted(entry.rglob("*")):
                    if item.is_file():
                        dest = target / item.relative_to(entry)
                        dest.parent.mkdir(parents=True, exist_ok=True)
                        os.replace(item, dest)
            else:
                os.replace(entry, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
