"""Benchmark: the whole default workflow (what `make run` runs) from a clean folder, timed.

Runs ``snakemake --cores N`` on the repository's Snakefile and default config in a fresh working
folder (``-d``; the repository's own ``results/`` and ``resources/demo`` are not touched), so every
rule runs: the demo subject's generation, segmentation, the musculoskeletal stage, the knee
assembly, the calibration (64-point design, 30 Bayesian evaluations, polish) and the lunge
prediction (20-point gain tuning). ``--cold-cache`` points ``KNEEFLOW_CACHE`` at an empty folder
so the run also builds the distance grids and tetrahedral meshes it normally finds in
``~/.cache/kneeflow``, as on a fresh machine (the figure a new user sees on a first run).

Writes ``benchmarks/results/workflow_demo.json``: the wall time against issue 6's 15 min, the
steps, every rule's wall time (its ``benchmark:`` file), the calibration's best objective and
evaluations, and a SHA-256 of the numeric outputs that hold no wall times (two runs, say with
``--cores 1`` and ``--cores 2``, or cold and warm, computed the same numbers when these agree).

Usage: ``.venv/bin/python benchmarks/workflow_demo.py [--cores 2] [--cold-cache] [--keep DIR]``
"""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import argparse
import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from figures import write_figures

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).parent / "snakemake"
TARGET_WALL_S = 15 * 60.0
#: outputs with no wall-time field: equal digests mean the same numbers
DIGESTED = ("results/demo/knee/knee.osim", "results/demo/ms/lunge/ik.csv", "results/demo/ms/lunge/id.csv",
            "results/demo/ms/lunge/muscle_forces.csv", "results/demo/calibration/calibrated.yaml",
            "results/demo/calibration/kinematics.csv", "results/demo/calibration/sensitivity.csv",
            "results/demo/calibration/identifiability.csv", "results/demo/prediction/lunge/kinematics.csv",
            "results/demo/prediction/lunge/forces.csv", "results/demo/prediction/lunge/pid.csv",
            "resources/demo/trials/knee_extension_kinematics.csv", "resources/demo/trials/lunge_knee_kinematics.csv")


def rule_walls_s(workdir: Path) -> dict:
    """Wall time (s) of every job, from the rules' benchmark files (``benchmarks/results/<subject>/``)."""
    walls = {}
    for tsv in sorted((workdir / "benchmarks" / "results").glob("*/*.tsv")):
        with open(tsv) as handle:
            rows = list(csv.DictReader(handle, delimiter="\t"))
        if rows:
            walls[f"{tsv.parent.name}/{tsv.stem}"] = float(rows[-1]["s"])
    return walls


def outputs_digest(workdir: Path) -> dict:
    """SHA-256 of each of :data:`DIGESTED` (None when missing) and of all of them together."""
    digests, combined = {}, hashlib.sha256()
    for name in DIGESTED:
        path = workdir / name
        digests[name] = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
        combined.update(f"{name}={digests[name]};".encode())
    return {"files": digests, "all": combined.hexdigest()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--cold-cache", action="store_true",
                        help="an empty KNEEFLOW_CACHE: the geometry caches are built as on a fresh machine")
    parser.add_argument("--keep", default=None,
                        help="working folder to run in and keep (must not exist); default a temporary one, removed")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "workflow_demo.json"))
    args = parser.parse_args(argv)
    if args.cores < 1:
        parser.error("--cores must be at least 1")
    if args.keep is not None and Path(args.keep).exists():
        parser.error(f"--keep {args.keep}: exists; give a new folder (nothing in it is overwritten)")
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="kneeflow-workflow-"))
    workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    cache = None
    if args.cold_cache:
        cache = Path(tempfile.mkdtemp(prefix="kneeflow-cache-"))
        env["KNEEFLOW_CACHE"] = str(cache)
    command = [str(SNAKEMAKE), "-s", str(REPO / "Snakefile"), "-d", str(workdir), "--cores", str(args.cores)]
    print(f"workflow_demo: {' '.join(command)}" + (f" (KNEEFLOW_CACHE={cache})" if cache else ""), flush=True)
    start = time.perf_counter()
    run = subprocess.run(command, env=env, capture_output=True, text=True)
    wall_s = time.perf_counter() - start
    log = run.stdout + run.stderr
    steps = [line.strip() for line in log.splitlines() if "steps (" in line]
    try:
        qc = json.loads((workdir / "results" / "demo" / "calibration" / "qc.json").read_text())
        calibration = {"best_objective": qc.get("best_objective"), "evaluations": qc.get("evaluations")}
    except (OSError, ValueError):
        calibration = None
    figures = {
        "command": ".venv/bin/python benchmarks/workflow_demo.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "snakemake": " ".join(command[1:]),
        "cores": args.cores, "cache": "cold (empty KNEEFLOW_CACHE)" if cache else "as found (KNEEFLOW_CACHE or ~/.cache/kneeflow)",
        "returncode": run.returncode, "steps": steps[-1] if steps else None,
        "wall_s": wall_s, "target_wall_s": TARGET_WALL_S, "within_target": run.returncode == 0 and wall_s <= TARGET_WALL_S,
        "rule_wall_s": rule_walls_s(workdir), "calibration": calibration, "outputs_sha256": outputs_digest(workdir),
        "workdir": str(workdir) if args.keep else None,
    }
    if run.returncode != 0:
        figures["error_tail"] = log[-3000:]
    write_figures(args.out, figures, echo=False)
    print(json.dumps({k: figures[k] for k in ("returncode", "steps", "wall_s", "within_target", "calibration")}, indent=1))
    print(f"workflow_demo: wrote {args.out}")
    if not args.keep:
        shutil.rmtree(workdir, ignore_errors=True)
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)
    return 0 if run.returncode == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
