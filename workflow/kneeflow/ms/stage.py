"""Musculoskeletal stage: markers (+ ground reactions) -> IK, ID, muscle forces, per trial.

Plain-function core :func:`musculoskeletal_analysis` (model and arrays in, dataclass out) and
the file-level :func:`run_ms` used by the CLI (``kneeflow ms``).

Knee secondary coordinates. Skin markers cannot resolve the five tibiofemoral secondary and
the six patellofemoral coordinates of a 6-DOF knee, so in this stage they follow a function of
knee flexion: a configured table (``secondary_table``), or, for models whose quadriceps insert
on the patella and that carry patellofemoral contact meshes (DM, Lenhart 2015), one derived by
:func:`~kneeflow.ms.secondary.derive_patellofemoral_coupling` (patella kept on the trochlea by
an inextensible patellar tendon); otherwise they stay at their defaults. The outputs say which.
With the coupling, the knee-flexion equation of static optimisation uses constraint-consistent
generalised forces and moment arms: tau_flex + sum_s tau_s ds/dflex and r_flex + sum_s r_s
ds/dflex (virtual work along the coupled motion).

Ligaments and springs acting on the coupled or locked secondary coordinates belong to the knee
model, not to these dynamics: they are left out here (with them, OpenSim's static optimisation
on DM saw the patellar tendon at about 12 kN and failed at half the frames).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..provenance import provenance, staged_directory, write_json

log = logging.getLogger("kneeflow.ms")


@dataclass
class MSSettings:
    """Everything the stage takes from config (SI units)."""

    max_gap_s: float = 0.1
    marker_cutoff_hz: float | None = 6.0
    coordinate_cutoff_hz: float = 6.0
    far_marker_threshold_m: float = 0.03
    marker_weights: dict = field(default_factory=dict)
    time_range_s: tuple | None = None
    reserve_optimal_force: float = 1.0
    reserve_weight: float = 1.0
    volume_weighted: bool = False
    so_coordinates: list | None = None
    skip_unsupported: bool = False

    @classmethod
    def from_config(cls, section: dict | None) -> "MSSettings":
        section = dict(section or {})
        time_range = section.get("time_range_s")
        return cls(max_gap_s=float(section.get("max_gap_s", 0.1)),
                   marker_cutoff_hz=section.get("marker_cutoff_hz", 6.0),
                   coordinate_cutoff_hz=float(section.get("coordinate_cutoff_hz", 6.0)),
                   far_marker_threshold_m=float(section.get("far_marker_threshold_mm", 30.0)) * 1e-3,
                   marker_weights=dict(section.get("marker_weights") or {}),
                   time_range_s=tuple(time_range) if time_range else None,
                   reserve_optimal_force=float(section.get("reserve_optimal_force", 1.0)),
                   reserve_weight=float(section.get("reserve_weight", 1.0)),
                   volume_weighted=bool(section.get("volume_weighted", False)),
                   so_coordinates=section.get("so_coordinates"),
                   skip_unsupported=bool(section.get("skip_unsupported", False)))


@dataclass
class MSResult:
    ik: object
    id: object
    so: object
    so_coordinates: list
    muscle_names: list
    coupling_source: str
    coupling: object | None
    qc: dict
    reaction: object | None = None


def default_so_coordinates(model, coupled: set[str]) -> list[str]:
    """Unlocked coordinates spanned by at least one muscle, without the ground joint's, the coupled
    ones and the knee secondary coordinates (their generalised forces are carried by contact and
    ligaments in the knee model, not by muscles)."""
    from .inverse_dynamics import _ground_coordinates
    from .inverse_kinematics import knee_secondary_coordinates
    from .paths import spanning_mask

    excluded = set(_ground_coordinates(model)) | set(coupled) | set(knee_secondary_coordinates(model))
    candidates = [c for c, coord in model.coordinates.items() if c not in excluded and not coord.locked]
    mask = spanning_mask(model, [m.path for m in model.muscles.values()], candidates)
    return [c for i, c in enumerate(candidates) if mask[:, i].any()]


def musculoskeletal_analysis(model, markers, loads=None, settings: MSSettings = MSSettings(),
                             coupling=None, reserves: dict | None = None) -> MSResult:
    """IK, ID, muscle-tendon geometry and static optimisation of one trial."""
    from .inverse_dynamics import inverse_dynamics
    from .inverse_kinematics import solve_ik
    from .muscle_model import RigidTendonMuscles, activation_bounds, lengthening_speeds, muscle_volumes
    from .passive_moments import passive_moment_qc
    from .paths import moment_arms, muscle_tendon_lengths
    from .static_optimization import solve_static_optimization

    timings = {}
    t0 = time.perf_counter()
    coupled = set(coupling.values) if coupling is not None else set()
    driver = coupling.flexion_coordinate if coupling is not None else None
    log.info("inverse kinematics: %d frames, %d markers", len(markers.time_s), len(markers.names))
    ik = solve_ik(model, markers, weights=settings.marker_weights or None,
                  secondary=(coupling.evaluate if coupling is not None else None),
                  secondary_driver=driver, time_range=settings.time_range_s,
                  allow_missing_markers=list(markers.all_zero_markers) if getattr(markers, "all_zero_markers", None) else False)
    timings["ik_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    log.info("inverse dynamics")
    dynamics = inverse_dynamics(model, ik.time_s, ik.q, loads, cutoff_hz=settings.coordinate_cutoff_hz,
                                coordinate_names=ik.coordinate_names)
    timings["id_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    names = list(model.muscles)
    so_coords = list(settings.so_coordinates or default_so_coordinates(model, coupled))
    geometry_coords = so_coords + sorted(coupled)
    q = dynamics.q
    log.info("muscle-tendon lengths and moment arms: %d muscles x %d coordinates", len(names), len(geometry_coords))
    lengths = muscle_tendon_lengths(model, q)
    arms, _mask = moment_arms(model, q, coordinate_names=geometry_coords)
    # lengthening speeds from the moment arms and coordinate speeds (OpenSim's
    # GeometryPath::getLengtheningSpeed), not finite differences of lengths that jump where a
    # wrap switches sides. Moment arms about an independent coordinate already include the motion
    # of the coordinates coupled to it, so only the independent (SO) coordinates are summed.
    qdot = np.stack([dynamics.qdot[:, dynamics.coordinate_names.index(c)] for c in so_coords], axis=1)
    velocities = lengthening_speeds(arms[:, :, : len(so_coords)], qdot)
    tau = np.stack([dynamics.column(c) for c in geometry_coords], axis=1)
    if coupling is not None and driver in so_coords:
        # constraint-consistent knee-flexion equation along the coupled motion (module notes)
        flex = q[:, ik.coordinate_names.index(driver)]
        slopes = coupling.derivative(flex)
        k = geometry_coords.index(driver)
        for name in coupled:
            j = geometry_coords.index(name)
            arms[:, :, k] += arms[:, :, j] * slopes[name][:, None]
            tau[:, k] += tau[:, j] * slopes[name]
    arms = arms[:, :, : len(so_coords)]
    tau = tau[:, : len(so_coords)]
    timings["muscle_geometry_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    muscles = RigidTendonMuscles(model.muscles)
    gain, passive = muscles.force_coefficients(lengths, velocities)
    reserve = np.array([(reserves or {}).get(c, settings.reserve_optimal_force) for c in so_coords], float)
    volumes = None
    if settings.volume_weighted:
        volumes = muscle_volumes(np.array([m.max_isometric_force for m in model.muscles.values()]),
                                 np.array([m.optimal_fiber_length for m in model.muscles.values()]))
    log.info("static optimisation: %d frames (OSQP)", len(q))
    so = solve_static_optimization(arms, gain, passive, tau, reserve, reserve_weight=settings.reserve_weight,
                                   volume_weighted=settings.volume_weighted, muscle_volumes=volumes,
                                   activation_bounds=activation_bounds(model.muscles.values(), source=model.path))
    timings["so_s"] = time.perf_counter() - t0

    reaction = None
    if "knee_r" in model.joints and "knee_flex_r" in model.coordinates:
        from .joint_reactions import knee_reaction_from_model

        t0 = time.perf_counter()
        ratio = None
        if coupling is not None and "tendon_to_quadriceps_force" in coupling.diagnostics:
            grid = coupling.flexion
            values = np.asarray(coupling.diagnostics["tendon_to_quadriceps_force"], dtype=float)
            ratio = lambda flex: np.interp(flex, grid, values)  # noqa: E731
        adduction = dynamics.column("knee_add_r") if "knee_add_r" in dynamics.coordinate_names else None
        reaction = knee_reaction_from_model(model, dynamics.time_s, q, so.muscle_forces, names, loads,
                                            adduction_moment=adduction, tendon_to_quadriceps=ratio)
        timings["joint_reactions_s"] = time.perf_counter() - t0

    qc = {
        "ik": ik.summary(settings.far_marker_threshold_m),
        "far_markers": ik.flag_far_markers(settings.far_marker_threshold_m),
        "pelvis_residuals": _residual_summary(dynamics),
        "static_optimisation": so.summary(),
        "reserve_use_rms": dict(zip(so_coords, np.sqrt(np.nanmean(so.reserve_forces ** 2, axis=0)).tolist())),
        "frames_at_bound": [int(i) for i in np.flatnonzero(so.at_upper_bound.any(axis=1))],
        "frames_failed": [int(i) for i in np.flatnonzero(~so.ok)],
        "so_coordinates": so_coords,
        "secondary_coordinates": (coupling.source if coupling is not None else
                                  "locked at their default values (no coupling configured or derivable)"),
        "ligaments_in_dynamics": "none: ligaments and springs on the secondary coordinates belong to the knee model",
        "timings_s": timings,
    }
    passive_qc = passive_moment_qc(dynamics.coordinate_names, q, so_coords, np.einsum("nm,nmc->nc", passive, arms))
    if passive_qc:
        qc["passive_muscle_moments"] = {
            "reference": "Riener & Edrich 1999, J Biomech 32:539 (relaxed subjects, every passive structure; "
                         "knee extension-limit term left out), at the trial's hip, knee and ankle angles",
            **passive_qc}
    body_weight = 9.80665 * sum(b.mass for b in model.bodies.values())
    unsupported = _unsupported_weight_warning(qc["pelvis_residuals"], body_weight)
    if unsupported:
        log.warning(unsupported)
        qc["warnings"] = [unsupported]
    if reaction is not None:
        qc["tibiofemoral_reaction"] = {
            "method": "muscle forces + net intersegmental force (Newton's law of the distal bodies), "
                      "medial/lateral split at +-20 mm (Winby et al. 2009); quadriceps through the "
                      "patellar tendon", "peak_total_N": float(np.nanmax(reaction.total)),
            "peak_total_body_weights": float(np.nanmax(reaction.total) / body_weight),
            "frames_with_liftoff": int(np.count_nonzero(reaction.liftoff))}
    return MSResult(ik, dynamics, so, so_coords, names,
                    coupling.source if coupling is not None else "default", coupling, qc, reaction)


#: a pelvis residual force above this share of body weight (RMS) means external support the loads
#: lack (a residual of a few per cent is the usual mismatch of model and force plates)
UNSUPPORTED_WEIGHT_FRACTION = 0.25


def _unsupported_weight_warning(residuals: dict, body_weight_n: float) -> str | None:
    """A warning when the pelvis residual force (RMS of its translational components) exceeds
    :data:`UNSUPPORTED_WEIGHT_FRACTION` of body weight, else None."""
    forces = [v["rms"] for v in residuals.values() if v["unit"] == "N"]
    if not forces or body_weight_n <= 0:
        return None
    total = float(np.sqrt(np.sum(np.square(forces))))
    if total <= UNSUPPORTED_WEIGHT_FRACTION * body_weight_n:
        return None
    return (f"the pelvis residual force is {total:.0f} N RMS ({total / body_weight_n:.0%} of body weight): "
            "the trial has external support that its loads do not include (a seat, a harness, a force plate "
            "missing from the external loads?); the joint moments and muscle forces carry that error")


def _residual_summary(dynamics) -> dict:
    out = {}
    for name in dynamics.residual_coordinates:
        values = dynamics.column(name)
        unit = dynamics.units[dynamics.coordinate_names.index(name)]
        out[name] = {"rms": float(np.sqrt(np.mean(values ** 2))), "max_abs": float(np.max(np.abs(values))),
                     "unit": unit}
    return out


def _load_markers(path):
    from .motion_io import read_c3d, read_trc

    path = Path(path)
    return read_c3d(path) if path.suffix.lower() == ".c3d" else read_trc(path)


def run_ms(model_path, markers_path, out_dir, grf_path=None, external_loads_path=None, reserves_path=None,
           secondary_table=None, geometry_dir=None, config_section: dict | None = None,
           static_path=None, mass_kg: float | None = None) -> dict:
    """Run the stage on files and write ``out_dir/{ik,id,muscle_forces,activations}.csv``, ``qc.json``."""
    from .inverse_dynamics import loads_from_external_loads
    from .motion_io import check_time_coverage, read_external_loads, read_storage
    from .osim import parse_force_set, parse_osim
    from .secondary import coupling_from_table, derive_patellofemoral_coupling
    from .signal import fill_gaps, lowpass_markers

    settings = MSSettings.from_config(config_section)
    model = parse_osim(model_path, skip_unsupported=settings.skip_unsupported)
    scaling_report = None
    if static_path:
        from .scaling import scale_model

        log.info("scaling the model from the static trial %s", static_path)
        model, scaling_report = scale_model(model, _load_markers(static_path), mass_kg=mass_kg)
    markers = _load_markers(markers_path)
    markers, gap_report = fill_gaps(markers, settings.max_gap_s)
    if settings.marker_cutoff_hz:
        markers, _ = lowpass_markers(markers, float(settings.marker_cutoff_hz))
    loads = None
    if grf_path or external_loads_path:
        if not (grf_path and external_loads_path):
            raise InputError(grf_path or external_loads_path, "ground reactions",
                             "both a force file (--grf) and an external-loads file (--external-loads)",
                             "only one of them")
        storage = read_storage(grf_path)
        forces, _datafile = read_external_loads(external_loads_path, known_bodies=set(model.bodies))
        times = markers.time_s
        if settings.time_range_s:
            start, stop = settings.time_range_s
            times = times[(times >= start) & (times <= stop)]
        check_time_coverage(times, storage.time_s, grf_path)
        loads = loads_from_external_loads(storage, forces, model)
    reserves = None
    if reserves_path:
        records = parse_force_set(reserves_path, model)
        reserves = {r.properties.get("coordinate"): float(r.properties.get("optimal_force", 1.0))
                    for r in records.values() if r.type == "CoordinateActuator"}
    coupling = None
    if secondary_table:
        coupling = coupling_from_table(secondary_table, model)
    elif geometry_dir and model.contact_meshes:
        log.info("deriving the patellofemoral coupling from the contact meshes in %s", geometry_dir)
        coupling = derive_patellofemoral_coupling(model, geometry_dir)
    result = musculoskeletal_analysis(model, markers, loads, settings, coupling, reserves)
    result.qc["gap_filling"] = gap_report
    if scaling_report is not None:
        result.qc["scaling"] = {"static_trial": str(static_path), "mass_kg": mass_kg,
                                "scale_factors": scaling_report["scale_factors"],
                                "marker_rms_after_m": scaling_report["rms_after_m"]}

    prov = provenance({"ms": config_section or {}}, {
        "model": model_path, "markers": markers_path, "grf": grf_path, "external_loads": external_loads_path,
        "reserves": reserves_path, "secondary_table": secondary_table, "static": static_path})
    from .motion_io import write_storage

    with staged_directory(out_dir) as tmp:
        _write_csv(tmp / "ik.csv", result.ik.time_s, result.ik.coordinate_names, result.ik.q,
                   units={c: ("rad" if model.coordinates[c].motion_type == "rotational" else "m")
                          for c in result.ik.coordinate_names})
        result.ik.write_mot(tmp / "ik.mot", model)
        _write_csv(tmp / "id.csv", result.id.time_s, result.id.labels, result.id.generalized_forces,
                   units=dict(zip(result.id.labels, result.id.units)))
        write_storage(tmp / "id.sto", result.id.time_s, result.id.labels, result.id.generalized_forces,
                      name="inverse_dynamics")
        _write_csv(tmp / "muscle_forces.csv", result.id.time_s, result.muscle_names, result.so.muscle_forces,
                   units={m: "N" for m in result.muscle_names})
        _write_csv(tmp / "activations.csv", result.id.time_s, result.muscle_names, result.so.activations,
                   units={m: "" for m in result.muscle_names})
        if coupling is not None:
            coupling.to_csv(tmp / "secondary_coordinates.csv")
        if result.reaction is not None:
            r = result.reaction
            columns = ["tf_total", "tf_compressive", "tf_medial", "tf_lateral", "tf_x_tibia", "tf_y_tibia",
                       "tf_z_tibia"]
            values = np.column_stack([r.total, r.compressive, r.medial, r.lateral, r.contact_force])
            _write_csv(tmp / "joint_reactions.csv", result.id.time_s, columns, values,
                       units={c: "N" for c in columns})
        if scaling_report is not None:
            from .scaling import save_scaled_model

            save_scaled_model(model, tmp / "scaled_model.json", report=scaling_report)
        write_json(tmp / "qc.json", {**result.qc, "provenance": prov})
    return result.qc


def _write_csv(path, time_s, names, values, units: dict):
    """One header row; SI units in the column names where ambiguous (``<name>_<unit>``)."""
    import pandas as pd

    columns = {"time_s": np.asarray(time_s)}
    for i, name in enumerate(names):
        unit = units.get(name, "")
        unit = unit.replace(" ", "")
        columns[f"{name}_{unit}" if unit else name] = np.asarray(values)[:, i]
    frame = pd.DataFrame(columns)
    tmp = Path(path).with_name(f".{Path(path).name}.tmp")
    frame.to_csv(tmp, index=False, float_format="%.9g")
    tmp.replace(path)
