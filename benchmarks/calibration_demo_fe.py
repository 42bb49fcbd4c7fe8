"""Benchmark: the demo calibration with finite-element contact (not yet the default). Writes
``benchmarks/results/calibration_demo_fe.json``.

What it does, as the issue asks of the default: the truth knee's knee extension is simulated
with finite-element insert contact on a finer mesh (2 mm bulk, 1 mm contact) than the
calibration's (the FE defaults, 3 mm / 1.5 mm), noise 0.3 mm / 0.3 deg added, and the calibration
(64-point design + 30 Bayesian evaluations + polish, 2 workers, the config's other settings) run
with finite-element contact on it; then the recovery of the hidden true reference strains.
The patellofemoral pair stays elastic foundation, with its forces along the femoral
component's normal (``ef: {force_direction: target}``), so that every contact is conservative
and the equilibrium is one potential's minimisation (the casting-normal direction leaves the
FE solve stalling). The trial stops at ``--max-flexion`` (default 75 deg): past about 79.5 deg
the FE demo knee has no equilibrium near the previous frame's (its internal rotation is held by
the insert's conformity alone, collaterals slack, the tangent's lowest eigenvalue falling to
~10 N m/rad, then the solution jumps), measured in this session.

Needs ``make run``'s ``results/demo/knee/knee.osim`` and ``resources/demo/trials/knee_extension_truth.sto``.

Usage: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/calibration_demo_fe.py [--max-flexion 75]
[--calibration-fe '{"mesh_size_m": 0.002, "contact_mesh_size_m": 0.001}']``
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import yaml
from figures import design_and_refinement_wall_s, phase_walls, write_figures

REPO = Path(__file__).resolve().parents[1]
KNEE = REPO / "results" / "demo" / "knee" / "knee.osim"
MOTION = REPO / "resources" / "demo" / "trials" / "knee_extension_truth.sto"
CONTACT = {"knee_contact": "fe", "pf_contact": "ef"}
EF = {"force_direction": "target"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-flexion", type=float, default=75.0, help="the trial's last flexion (deg)")
    parser.add_argument("--calibration-fe", default=None, help="FE settings of the calibration's knee (JSON)")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "calibration_demo_fe.json"))
    args = parser.parse_args(argv)
    missing = [str(p) for p in (KNEE, MOTION) if not p.is_file()]
    if missing:
        print(f"calibration_demo_fe: skipped, missing {', '.join(missing)} (run `make run` first)")
        return 0
    warnings.simplefilter("ignore")
    from kneeflow.calibrate.recovery import write_recovery
    from kneeflow.calibrate.stage import run_calibration
    from kneeflow.demo.knee_extension import TRUTH_FE, generate_knee_extension

    work = Path(args.out).with_suffix("")
    work.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    truth = generate_knee_extension(KNEE, MOTION, work / "measured.csv", work / "truth.csv", work / "truth.json",
                                    contact=CONTACT, fe_settings=TRUTH_FE, ef_settings=EF,
                                    max_flexion_deg=args.max_flexion)
    truth_s = time.perf_counter() - start
    section = dict(yaml.safe_load((REPO / "config" / "config.yaml").read_text())["calibration"])
    section.update(workers=2, contact=CONTACT, ef=EF)
    if args.calibration_fe:
        section["fe"] = json.loads(args.calibration_fe)
    start = time.perf_counter()
    qc = run_calibration(KNEE, work / "measured.csv", None, work / "calibration", section)
    wall = time.perf_counter() - start
    recovery = write_recovery(work / "calibration" / "calibrated.yaml", work / "calibration" / "sensitivity.csv",
                              work / "calibration" / "identifiability.csv", work / "truth.json",
                              work / "calibration" / "validation.json",
                              combinations_csv=work / "calibration" / "identifiable_combinations.csv")
    phases = phase_walls(work / "calibration" / "doe.csv")
    figures = {
        "truth": {"contact": CONTACT, "ef": EF, "fe": TRUTH_FE, "frames": truth["trial"]["frames"],
                  "flexion_deg": truth["trial"]["flexion_deg"], "wall_s": truth_s},
        "calibration": {"contact": CONTACT, "ef": EF, "fe": section.get("fe") or "FiniteElementContact defaults",
                        "wall_s": wall, "target_design_and_refinement_wall_s": 300.0,
                        "design_and_refinement_wall_s_estimate": design_and_refinement_wall_s(phases),
                        "phases": phases, "evaluations": qc["evaluations"], "failed": qc["failed"],
                        "best_objective": qc["best_objective"], "initial": qc["initial"]},
        "recovery": {k: v for k, v in recovery.items() if k != "provenance"},
        "note": "design_and_refinement_wall_s_estimate: their evaluations' summed wall time over the 2 workers",
    }
    write_figures(args.out, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
