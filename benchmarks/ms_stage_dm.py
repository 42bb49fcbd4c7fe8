"""Benchmark: the whole musculoskeletal stage on DM_ngait_tmf_slow1 (wall time, 2 cores).

Runs ``kneeflow ms`` on the full treadmill trial (force-covered frames), with the DM reserve
actuators and the patellofemoral coupling derived from the DM contact meshes, and writes
``benchmarks/results/ms_stage_dm.json`` with the wall time of the process and of each step,
the frame count, marker RMS, pelvis residuals and reserve use. Target: under 60 s.

Usage: ``.venv/bin/python benchmarks/ms_stage_dm.py``
"""

from __future__ import annotations

import kneeflow  # noqa: F401  (first: kneeflow pins numpy's CPU dispatch before numpy loads)
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DM = REPO.parent / "shared" / "data" / "grand_challenge_DM"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "ms_stage_dm.json"))
    parser.add_argument("--time-range", type=float, nargs=2, default=(0.4625, 16.78),
                        help="trial window (s); default: the frames the force file covers")
    args = parser.parse_args(argv)
    if not (DM / "DM.osim").is_file():
        print(f"ms_stage_dm: real data not found at {DM}; benchmark skipped", file=sys.stderr)
        return 0
    motion = DM / "motion"
    work = Path(tempfile.mkdtemp(prefix="kneeflow-ms-"))
    command = [str(Path(sys.executable).parent / "kneeflow"), "-q", "ms", "--model", str(DM / "DM.osim"),
               "--markers", str(motion / "DM_ngait_tmf_slow1.trc"),
               "--grf", str(motion / "DM_ngait_tmf_slow1_grf.sto"),
               "--external-loads", str(motion / "DM_ngait_tmf_slow1_external_loads.xml"),
               "--reserves", str(DM / "DM_reserve_actuators.xml"), "--geometry", str(DM / "geometry"),
               "--time-range", *map(str, args.time_range), "--out", str(work / "out")]
    t0 = time.perf_counter()
    run = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if run.returncode != 0:
        print(run.stderr[-3000:], file=sys.stderr)
        raise SystemExit(f"ms_stage_dm: kneeflow ms failed (exit {run.returncode})")
    qc = json.loads((work / "out" / "qc.json").read_text())
    figures = {
        "trial": "DM_ngait_tmf_slow1", "time_range_s": list(args.time_range), "limit_wall_s": 60.0,
        "process_wall_s": wall, "steps_s": qc["timings_s"], "frames": qc["ik"]["n_frames"],
        "marker_rms": {k: v for k, v in qc["ik"].items() if "rms" in k},
        "pelvis_residuals": qc["pelvis_residuals"], "reserve_use_rms": qc["reserve_use_rms"],
        "frames_failed": len(qc["frames_failed"]), "frames_at_bound": len(qc["frames_at_bound"]),
        "secondary_coordinates": qc["secondary_coordinates"],
        "passive_muscle_moments": qc.get("passive_muscle_moments"),
    }
    figures["within_limit"] = wall <= figures["limit_wall_s"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps({k: figures[k] for k in ("process_wall_s", "steps_s", "frames", "frames_failed",
                                              "within_limit")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
