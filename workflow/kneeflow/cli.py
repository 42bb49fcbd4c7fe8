"""``kneeflow`` command line: one subcommand per stage, each a thin wrapper of a plain function.

Bad input ends with one line ``kneeflow: error: <file>: <field>: expected ...`` and exit code 2;
nothing partial is written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from . import __version__
from .errors import InputError


def _read_config(path: str | None) -> dict:
    if not path:
        return {}
    import yaml

    config_path = Path(path)
    if not config_path.is_file():
        raise InputError(config_path, "--config", "an existing YAML config file", "no such file")
    try:
        loaded = yaml.safe_load(config_path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(config_path, "--config", "valid YAML", str(exc).splitlines()[0]) from None
    if not isinstance(loaded, dict):
        raise InputError(config_path, "--config", "a mapping at the top level", type(loaded).__name__)
    from .config import check_command_config

    check_command_config(loaded, config_path)
    return loaded


def _cmd_demo(args) -> dict:
    from .demo.generate import generate_demo_subject

    section = _read_config(args.config).get("demo", {})
    return generate_demo_subject(
        args.out, seed=args.seed if args.seed is not None else int(section.get("seed", 0)),
        spacing_m=float(section.get("spacing_mm", 0.5)) * 1e-3,
        noise_hu=float(section.get("noise_hu", 20.0)),
        psf_sigma_m=float(section.get("psf_sigma_mm", 0.4)) * 1e-3)


def _cmd_phantom_ct(args) -> dict:
    from .imaging.phantom import run_phantom_ct

    specs = []
    for item in args.mesh:
        parts = item.split(":")
        if len(parts) not in (2, 3):
            raise InputError(None, "--mesh", "PATH:MATERIAL or PATH:MATERIAL:POSE_JSON", item)
        specs.append((parts[0], parts[1], parts[2] if len(parts) == 3 else ""))
    return run_phantom_ct(specs, args.out, spacing_m=args.spacing_mm * 1e-3, margin_m=args.margin_mm * 1e-3,
                          rotation_deg=tuple(args.rotation_deg), psf_sigma_m=args.psf_sigma_mm * 1e-3,
                          noise_hu=args.noise_hu, seed=args.seed, units=args.units)


def _cmd_segment(args) -> dict:
    from .segment.stage import run_segment

    config = _read_config(args.config)
    cad = {}
    for item in args.cad or []:
        name, _, path = item.partition("=")
        if not path:
            raise InputError(None, "--cad", "NAME=PATH (e.g. femoral_component=cad/femoral.stl)", item)
        cad[name] = path
    qc = run_segment(args.image, args.out, labels_path=args.labels, label_table_path=args.label_table,
                     cad_paths=cad, reference_dir=args.reference, config_section=config.get("segment", {}),
                     side=args.side)
    return {"structures": {k: {"faces": v["faces"], "watertight": v["watertight"]}
                           for k, v in qc["structures"].items()},
            "timings_s": qc["timings_s"]}


def _cmd_ms(args) -> dict:
    from .ms.stage import run_ms

    section = dict(_read_config(args.config).get("ms", {}))
    if args.mass_kg is not None and not args.static:
        raise InputError(None, "--mass-kg", "--static as well (the mass scales the model from the static trial)",
                         "no --static")
    if args.time_range and not args.time_range[0] < args.time_range[1]:
        raise InputError(None, "--time-range", "START_S < END_S", f"{args.time_range[0]:g} {args.time_range[1]:g}")
    if args.skip_unsupported:
        section["skip_unsupported"] = True
    if args.time_range:
        section["time_range_s"] = list(args.time_range)
    qc = run_ms(args.model, args.markers, args.out, grf_path=args.grf, external_loads_path=args.external_loads,
                reserves_path=args.reserves, secondary_table=args.secondary_table,
                geometry_dir=args.geometry, config_section=section, static_path=args.static,
                mass_kg=args.mass_kg)
    return {"ik": {k: qc["ik"][k] for k in ("n_frames",) if k in qc["ik"]},
            "far_markers": [m["marker"] for m in qc["far_markers"]],
            "frames_failed": len(qc["frames_failed"]), "timings_s": qc["timings_s"],
            "secondary_coordinates": qc["secondary_coordinates"]}


def _cmd_knee(args) -> dict:
    from .knee.stage import run_simulation

    if args.knee_command == "simulate":
        from .calibrate.stage import run_trial_simulation

        section = dict(_read_config(args.config).get("calibration", {})) if args.config else None
        qc = run_trial_simulation(args.knee, args.params, args.trial, args.loads, args.out, section,
                                  geometry_dir=args.geometry)
        return {k: qc[k] for k in ("simulation", "frames", "error", "parameters")}
    if args.knee_command == "assemble":
        from .knee.assemble import run_assemble

        section = dict(_read_config(args.config).get("knee_assembly", {}))
        summary = run_assemble(args.meshes, args.landmarks, args.out, ligaments=args.ligaments, side=args.side,
                               implant=not args.no_implant, config_section=section)
        return {k: summary[k] for k in summary if k in ("osim", "strands", "bundles", "contacts", "warnings")}

    section = dict(_read_config(args.config).get("knee", {}))
    if args.contact:
        section["contact"] = args.contact
    if getattr(args, "step", None):
        section["step_deg"] = args.step
    if args.knee_command == "passive-flexion":
        qc = run_simulation(args.model, args.out, "passive-flexion", geometry_dir=args.geometry,
                            config_section=section, max_flexion_deg=args.max_flexion)
    else:
        qc = run_simulation(args.model, args.out, "laxity", geometry_dir=args.geometry, config_section=section,
                            test=args.test, flexion_deg=args.flexion, loads=args.loads)
    return {k: qc[k] for k in ("simulation", "frames", "converged", "max_abs_residual", "pressure_maps")}


def _cmd_calibrate(args) -> dict:
    from .calibrate.stage import run_calibration

    section = dict(_read_config(args.config).get("calibration", {}))
    if args.workers is not None:
        section["workers"] = args.workers
    qc = run_calibration(args.knee, args.trial, args.loads, args.out, section, geometry_dir=args.geometry)
    summary = {k: qc[k] for k in ("best_objective", "initial", "evaluations", "failed", "wall_s")}
    return summary | _plot(args.out)


def _cmd_predict(args) -> dict:
    from .predict.stage import run_prediction

    section = dict(_read_config(args.config).get("prediction", {}))
    workers = args.workers if args.workers is not None else int(section.get("workers", 1))
    qc = run_prediction(args.knee, args.params, args.trial, args.loads, args.out, section,
                        geometry_dir=args.geometry, workers=workers)
    summary = {k: qc[k] for k in ("tracking", "gains", "steps", "tuning_failed", "wall_s")}
    return summary | _plot(args.out)


def _plot(folder, out=None, side: str = "right") -> dict:
    """The reviewer figures of a calibration (``doe.csv``), prediction (``pid.csv``) or
    musculoskeletal trial (``ik.csv``; its ``side``) folder."""
    folder = Path(folder)
    if (folder / "ik.csv").is_file() and (folder / "id.csv").is_file():
        from .ms.figures import write_trial_overview

        written = [write_trial_overview(folder, Path(out or folder / "figures") / "overview.png", side=side)]
    elif (folder / "doe.csv").is_file():
        from .calibrate.figures import write_calibration_figures

        written = write_calibration_figures(folder, out)
    elif (folder / "pid.csv").is_file():
        from .predict.figures import write_prediction_figures

        written = write_prediction_figures(folder, out)
    else:
        raise InputError(folder, "results folder", "a calibration folder (doe.csv, kinematics.csv, sensitivity.csv), "
                         "a prediction folder (pid.csv, kinematics.csv, forces.csv) or a musculoskeletal trial "
                         "folder (ik.csv, id.csv, muscle_forces.csv, joint_reactions.csv)",
                         "no such folder" if not folder.is_dir() else "none of doe.csv, pid.csv, ik.csv")
    return {"figures": [str(p) for p in written]}


def _cmd_plot(args) -> dict:
    return _plot(args.folder, args.out, args.side)


def _cmd_osim(args) -> dict:
    from .ms.osim import parse_osim

    return parse_osim(args.model, skip_unsupported=args.skip_unsupported).summary()


def _bounded(kind, low: float, high: float, what: str):
    """An argparse type: a finite ``kind`` (float or int) within [low, high], else a usage error
    naming the option and the range."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            value = None
        if value is None or not math.isfinite(value) or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what}, {low:g} to {high:g} (found {text!r})")
        return value
    return parse


#: commands whose --out is a file, not a folder
FILE_OUTPUT_COMMANDS = ("phantom-ct",)


def _check_folders(args) -> None:
    """--geometry and --reference, when given, are existing folders (a misspelt one would otherwise
    fall back silently to the meshes next to the model, or to no reference QC)."""
    for option in ("geometry", "reference"):
        folder = getattr(args, option, None)
        if folder and not Path(folder).is_dir():
            raise InputError(folder, f"--{option}", "an existing folder", "no such folder")


def _check_out(args) -> None:
    """--out: a folder (created if absent), or for phantom-ct a NIfTI file name; checked before any work."""
    out = getattr(args, "out", None)
    if not out:
        return
    out = Path(out)
    if args.command in FILE_OUTPUT_COMMANDS:
        if not out.name.endswith((".nii", ".nii.gz")):
            raise InputError(out, "--out", "a NIfTI file name (.nii or .nii.gz)", out.name)
        if out.is_dir():
            raise InputError(out, "--out", "a NIfTI file name (.nii or .nii.gz)", "a folder")
    elif out.exists() and not out.is_dir():
        raise InputError(out, "--out", "an output folder (created when absent)", "an existing file")


#: the sections of a --config file, as a stage's check names their fields (``knee.activation``)
CONFIG_SECTIONS = ("demo", "segment", "ms", "knee", "knee_assembly", "calibration", "prediction")


def _with_config_file(error: InputError, args) -> InputError:
    """A stage's check of a config value names the field (``knee.activation``) but not the file:
    the --config file it came from is added."""
    config = getattr(args, "config", None)
    section = error.field.split(".")[0].split(" ")[0]
    if error.path is None and config and section in CONFIG_SECTIONS:
        return InputError(config, error.field, error.expected, error.found)
    return error


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kneeflow", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"kneeflow {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="generate the synthetic demo subject (CT, implant CAD, truth)")
    demo.add_argument("--out", required=True, help="output folder, e.g. resources/demo")
    demo.add_argument("--seed", type=int, help="every random draw of the subject (default: the config's demo.seed, "
                                               "else 0)")
    demo.add_argument("--config", help="YAML config; its 'demo:' section is used")
    demo.set_defaults(func=_cmd_demo)

    phantom = sub.add_parser("phantom-ct", help="CT-like volume from closed meshes with a material each")
    phantom.add_argument("--mesh", action="append", required=True,
                         help="PATH:MATERIAL[:POSE_JSON] (materials: bone, metal, polyethylene, soft_tissue, fat)")
    phantom.add_argument("--out", required=True, help="output NIfTI (.nii.gz)")
    phantom.add_argument("--spacing-mm", type=_bounded(float, 0.05, 10.0, "a voxel spacing in mm"), default=0.5,
                         help="isotropic voxel spacing (mm, default 0.5)")
    phantom.add_argument("--margin-mm", type=_bounded(float, 0.0, 500.0, "a margin in mm"), default=20.0,
                         help="space around the meshes (mm, default 20)")
    phantom.add_argument("--rotation-deg", type=_bounded(float, -360.0, 360.0, "an angle in deg"), nargs=3,
                         default=(0.0, 0.0, 0.0), help="voxel-grid rotation, Euler xyz (deg): an oblique scan")
    phantom.add_argument("--psf-sigma-mm", type=_bounded(float, 0.0, 10.0, "a blur sd in mm"), default=0.4,
                         help="scanner blur, Gaussian sd (mm, default 0.4)")
    phantom.add_argument("--noise-hu", type=_bounded(float, 0.0, 1000.0, "a noise sd in HU"), default=20.0,
                         help="image noise sd (HU, default 20)")
    phantom.add_argument("--seed", type=int, default=0)
    phantom.add_argument("--units", choices=("m", "mm"), default="m", help="units of the mesh files")
    phantom.set_defaults(func=_cmd_phantom_ct)

    segment = sub.add_parser("segment", help="stage 1: CT -> label map, meshes, placed implants, landmarks, QC")
    segment.add_argument("image", help="CT volume (NIfTI, HU)")
    segment.add_argument("--out", required=True, help="output folder (gets meshes/ and segmentation/)")
    segment.add_argument("--labels", help="optional label map (NIfTI) on the image grid, used as given")
    segment.add_argument("--label-table", help="label names: TSV/CSV value,name, ITK-SNAP or Slicer table")
    segment.add_argument("--cad", action="append",
                         help="implant CAD mesh NAME=PATH; names: femoral_component, tibial_tray, "
                              "tibial_insert (in the tray's CAD frame), patellar_component")
    segment.add_argument("--side", choices=("right", "left"), default="right")
    segment.add_argument("--reference", help="folder of reference meshes <structure>.stl (+ poses.json) for QC")
    segment.add_argument("--config", help="YAML config; its 'segment:' section is used")
    segment.set_defaults(func=_cmd_segment)

    ms = sub.add_parser("ms", help="stage 2: markers (+ ground reactions) -> IK, ID, muscle forces")
    ms.add_argument("--model", required=True, help="OpenSim model (.osim)")
    ms.add_argument("--markers", required=True, help="marker trajectories (.trc or .c3d)")
    ms.add_argument("--grf", help="ground reactions (.sto/.mot)")
    ms.add_argument("--external-loads", help="OpenSim external-loads XML (which force acts on which body)")
    ms.add_argument("--reserves", help="reserve actuators (OpenSim ForceSet of CoordinateActuators)")
    ms.add_argument("--secondary-table", help="knee secondary coordinates over flexion (CSV)")
    ms.add_argument("--geometry", help="folder of the model's contact meshes (derives the patellofemoral coupling)")
    ms.add_argument("--time-range", type=float, nargs=2, metavar=("START_S", "END_S"))
    ms.add_argument("--static", help="static trial (.trc/.c3d): scale the model from it first")
    ms.add_argument("--mass-kg", type=_bounded(float, 20.0, 250.0, "a body mass in kg"),
                    help="subject mass for scaling (kg; with --static)")
    ms.add_argument("--skip-unsupported", action="store_true", help="skip model elements kneeflow cannot import")
    ms.add_argument("--out", required=True, help="output folder")
    ms.add_argument("--config", help="YAML config; its 'ms:' section is used")
    ms.set_defaults(func=_cmd_ms)

    knee = sub.add_parser("knee", help="knee model: assemble one from a segmentation; passive flexion, laxity and "
                                       "measured-trial simulations (quasi-static)")
    knee_sub = knee.add_subparsers(dest="knee_command", required=True)
    assemble = knee_sub.add_parser("assemble", help="write a knee .osim from the segmentation's meshes and landmarks")
    assemble.add_argument("--meshes", required=True, help="segmentation meshes folder (results/<subject>/meshes)")
    assemble.add_argument("--landmarks", required=True, help="segmentation/landmarks.json")
    assemble.add_argument("--ligaments", help="ligament table (CSV) or atlas (YAML); default the packaged atlas")
    assemble.add_argument("--side", default="right", choices=["right", "left"])
    assemble.add_argument("--no-implant", action="store_true", help="a native knee (no implant components)")
    assemble.add_argument("--out", required=True, help="output folder: knee.osim, geometry/, assembly.json")
    assemble.add_argument("--config", help="YAML config; its 'knee_assembly:' section is used")
    assemble.set_defaults(func=_cmd_knee)
    simulate = knee_sub.add_parser("simulate", help="a measured trial with given ligament parameters "
                                                    "(calibrated.yaml): kinematics vs measured, forces, pressure")
    simulate.add_argument("--knee", required=True, help="the knee .osim")
    simulate.add_argument("--params", required=True, help="calibrated.yaml of the calibration, or 'none'")
    simulate.add_argument("--trial", required=True, help="measured kinematics (.csv or .sto of body transforms)")
    simulate.add_argument("--loads", required=True, help="muscle_forces.csv of the trial (or the musculoskeletal "
                          "stage's trial folder holding it), or 'none'")
    simulate.add_argument("--geometry", help="folder of the contact meshes (default: next to the model)")
    simulate.add_argument("--out", required=True, help="output folder (kinematics.csv with the measured columns, "
                                                        "kinematics.mot, forces.csv, pressure/, qc.json)")
    simulate.add_argument("--config", help="YAML config; its 'calibration:' section (contact, posture, ...) is used "
                                           "(default: the settings recorded in --params' calibrated.yaml)")
    simulate.set_defaults(func=_cmd_knee)
    for name, help_text in (("passive-flexion", "flex the knee from 0 deg, muscles at a low activation, gravity on"),
                            ("laxity", "anterior drawer, varus-valgus or internal-external load sweep at one flexion")):
        cmd = knee_sub.add_parser(name, help=help_text)
        cmd.add_argument("--model", required=True, help="the knee: an OpenSim-JAM .osim (6-DOF knee_r and pf_r)")
        cmd.add_argument("--geometry", help="folder of the contact meshes (default: next to the model, geometry/)")
        cmd.add_argument("--contact", choices=["ef", "fe"], help="elastic foundation or finite element (default ef)")
        cmd.add_argument("--out", required=True, help="output folder")
        cmd.add_argument("--config", help="YAML config; its 'knee:' section is used")
        if name == "passive-flexion":
            cmd.add_argument("--max-flexion", type=_bounded(float, 1.0, 160.0, "knee flexion in deg"), required=True,
                             metavar="DEG")
            cmd.add_argument("--step", type=_bounded(float, 0.01, 30.0, "a flexion step in deg"), metavar="DEG",
                             help="flexion step (default 2 deg)")
        else:
            cmd.add_argument("--test", required=True, choices=["anterior_drawer", "varus_valgus", "internal_external"])
            cmd.add_argument("--flexion", type=_bounded(float, -20.0, 160.0, "knee flexion in deg"), required=True,
                             metavar="DEG")
            cmd.add_argument("--loads", type=_bounded(float, -5000.0, 5000.0, "a load in N or N m"), nargs="+",
                             required=True,
                             help="load values: N for the drawer (+ anterior), N m for torques (+ varus, + internal)")
        cmd.set_defaults(func=_cmd_knee)

    cal = sub.add_parser("calibrate", help="stage 3: calibrate ligament properties to a knee-extension trial "
                                           "(Latin hypercube, Bayesian refinement, sensitivity)")
    cal.add_argument("--knee", required=True, help="the knee: an OpenSim-JAM .osim (assembled or reference)")
    cal.add_argument("--trial", required=True, help="measured kinematics: CSV of Grood & Suntay columns, or an "
                                                     "OpenSim .sto of body transforms")
    cal.add_argument("--loads", required=True, help="muscle_forces.csv of the trial (time_s, <muscle>_N; or the "
                                                     "musculoskeletal stage's trial folder holding it), or 'none' "
                                                     "(muscles at calibration.activation)")
    cal.add_argument("--geometry", help="folder of the contact meshes (default: next to the model)")
    cal.add_argument("--workers", type=_bounded(int, 1, 256, "a number of processes"), help="processes for the design and the refinement (default: the "
                                                 "config's calibration.workers, else 1; the numbers do not "
                                                 "depend on it)")
    cal.add_argument("--out", required=True, help="output folder (doe.csv, calibrated.yaml, sensitivity.csv, "
                                                   "identifiability.csv, identifiable_combinations.csv, "
                                                   "kinematics.csv, qc.json, figures/)")
    cal.add_argument("--config", help="YAML config; its 'calibration:' section is used, and must list the "
                                      "parameters to calibrate (calibration.parameters)")
    cal.set_defaults(func=_cmd_calibrate)

    pred = sub.add_parser("predict", help="stage 4: load-controlled prediction (PID quadriceps force and "
                                          "internal-external torque; gains by Latin hypercube)")
    pred.add_argument("--knee", required=True, help="the knee: an OpenSim-JAM .osim")
    pred.add_argument("--params", required=True, help="calibrated.yaml of the calibration, or 'none'")
    pred.add_argument("--trial", required=True, help="the flexion (and rotation) to follow: a Grood & Suntay CSV, "
                                                      "the musculoskeletal stage's ik.csv or its trial folder")
    pred.add_argument("--loads", required=True, help="the musculoskeletal stage's trial folder (id.csv, "
                                                      "muscle_forces.csv, scaled_model.json), or 'none'")
    pred.add_argument("--geometry", help="folder of the contact meshes (default: next to the model)")
    pred.add_argument("--workers", type=_bounded(int, 1, 256, "a number of processes"),
                      help="processes for the gain tuning (default: the config's prediction.workers, else 1; "
                           "the numbers do not depend on it)")
    pred.add_argument("--out", required=True, help="output folder (gains.csv, kinematics.csv, kinematics.mot, "
                                                    "forces.csv, pid.csv, pressure/, stress.csv and stress/ with "
                                                    "finite-element contact, qc.json, figures/)")
    pred.add_argument("--config", help="YAML config; its 'prediction:' section is used")
    pred.set_defaults(func=_cmd_predict)

    plot = sub.add_parser("plot", help="reviewer figures (PNG) of a calibration, prediction or musculoskeletal "
                                       "trial folder; calibrate and predict write them too")
    plot.add_argument("folder", help="the output folder of kneeflow calibrate, kneeflow predict or a trial of "
                                     "kneeflow ms")
    plot.add_argument("--out", help="where the figures go (default: FOLDER/figures)")
    plot.add_argument("--side", choices=("right", "left"), default="right",
                      help="the leg drawn for a musculoskeletal trial (default: right)")
    plot.set_defaults(func=_cmd_plot)

    osim = sub.add_parser("osim", help="read an OpenSim .osim model and print what kneeflow imports from it")
    osim.add_argument("model", help="OpenSim 4.x model file")
    osim.add_argument("--skip-unsupported", action="store_true",
                      help="skip element types kneeflow cannot import (they are listed in the summary)")
    osim.set_defaults(func=_cmd_osim)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    try:
        _check_out(args)
        _check_folders(args)
        summary = args.func(args)
    except InputError as exc:
        print(f"kneeflow: error: {_with_config_file(exc, args)}", file=sys.stderr)
        return 2
    if summary is not None and not args.quiet:
        from .provenance import to_jsonable

        try:
            print(json.dumps(to_jsonable(summary), indent=2))
        except BrokenPipeError:  # e.g. piped into `head`
            sys.stderr.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
