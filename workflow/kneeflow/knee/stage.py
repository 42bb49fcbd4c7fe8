"""Knee simulations as files: ``kinematics.csv``, ``forces.csv``, ``pressure/<frame>.ply``, ``qc.json``.

``kinematics.csv``: one row per frame; the simulation's labels (e.g. ``flexion_deg``), the knee's
``.osim`` coordinates under their own names (OpenSim units: rad, m) and the Grood & Suntay
coordinates (``tf_*``/``pf_*``, SI units in the names). ``forces.csv``: every ligament bundle
(``<bundle>_N``, summed strand tension), each contact pair's total, medial and lateral force and
centre of pressure (``_cop_x_m`` ..., casting-body frame; empty without contact),
contact area, peak and area-weighted 95th-percentile pressure, and every muscle's tension. Pressure maps: the casting mesh of
each contact pair with a per-face ``pressure_pa`` property (PLY, metres, casting-body frame),
at the chosen frames. With finite-element contact also ``stress.csv`` and ``stress/<frame>.vtu``
(von Mises stress of the insert or button, ParaView). A simulation over time (a measured trial,
a prediction) also writes ``kinematics.mot``: every coordinate of the knee's ``.osim`` per frame,
for playing the result on that model in OpenSim (:func:`write_motion`). Everything is written to
a staging folder and moved into place only when the whole simulation succeeded.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
import trimesh

from ..errors import InputError
from ..provenance import provenance, staged_directory, write_json
from .equilibrium import EquilibriumError, equilibrium_settings
from .model import CONTACT_MODELS, KneeModel, knee_from_osim
from .simulate import SimulationResult, laxity_test, passive_flexion


def kinematics_table(knee: KneeModel, result: SimulationResult) -> pd.DataFrame:
    rows = []
    for state, label in zip(result.states, result.labels):
        row = dict(label)
        row[knee.flexion] = state.flexion_rad
        row.update({c: float(v) for c, v in zip(knee.secondary, state.q)})
        gs = knee.grood_suntay({b: T[None] for b, T in state.poses.items()})
        row.update({k: float(v[0]) for k, v in gs.items()})
        rows.append(row)
    return pd.DataFrame(rows)


def write_motion(knee: KneeModel, result: SimulationResult, path: Path) -> Path | None:
    """Write the frames of ``result`` as an OpenSim motion (``.mot``) for the knee's ``.osim``.

    Every coordinate of the model is a column (flexion and the secondary coordinates as solved,
    the others at the knee's posture or default), rotations in degrees (``inDegrees=yes``),
    translations in metres, time from the frames' ``time_s`` labels: load it onto the model in
    the OpenSim GUI (File > Load Motion) to play the result. ``None`` (nothing written) when the
    frames carry no increasing ``time_s`` (passive flexion and laxity tests are indexed by angle
    or load, not time).
    """
    from ..ms.motion_io import write_storage

    time_s = np.array([label.get("time_s", np.nan) for label in result.labels], dtype=float)
    if len(time_s) == 0 or not np.isfinite(time_s).all() or np.any(np.diff(time_s) <= 0):
        return None
    flexion_rad = np.array([state.flexion_rad for state in result.states])
    secondary = np.array([state.q for state in result.states])
    values = knee.coordinate_matrix(flexion_rad, secondary)
    names = knee.osim.coordinate_names
    rotational = np.array([knee.osim.coordinates[c].motion_type == "rotational" for c in names])
    values[:, rotational] = np.degrees(values[:, rotational])
    return write_storage(path, time_s, names, values, in_degrees=True, name=f"kneeflow_{result.name}")


def forces_table(knee: KneeModel, result: SimulationResult) -> pd.DataFrame:
    rows = []
    for state, label in zip(result.states, result.labels):
        row = dict(label)
        bundles = {}
        for b, idx in knee.strands.bundles.items():
            bundles[f"{b}_N"] = float(state.strand_force_n[idx].sum())
        row.update(bundles)
        for pair in knee.contacts:
            res = state.contacts[pair.name]
            for part, mask in pair.compartments().items():
                summary = res.summary(mask)
                row[f"{pair.name}_{part}_N"] = summary["force_n"]
                for axis, value in zip("xyz", summary["centre_of_pressure_m"]):
                    row[f"{pair.name}_{part}_cop_{axis}_m"] = float(value)
                if part == "total":
                    row[f"{pair.name}_area_m2"] = summary["area_m2"]
                    row[f"{pair.name}_peak_pressure_pa"] = summary["peak_pressure_pa"]
                    row[f"{pair.name}_pressure_p95_pa"] = summary["pressure_p95_pa"]
        row.update({f"{m}_N": float(f) for m, f in zip(knee.muscles, state.muscle_force_n)})
        rows.append(row)
    return pd.DataFrame(rows)


def write_pressure_maps(knee: KneeModel, result: SimulationResult, frames, folder: Path) -> list[str]:
    """One PLY per contact pair and chosen frame, per-face ``pressure_pa`` (casting frame, m)."""
    written = []
    folder.mkdir(parents=True, exist_ok=True)
    for k in frames:
        state = result.states[k]
        for pair in knee.contacts:
            model = pair.model
            if hasattr(model, "surface_points_m") and hasattr(model, "triangles"):   # finite element
                vertices, faces = model.surface_points_m, model.triangles
            elif getattr(model, "casting", None) is not None:                       # elastic foundation
                vertices, faces = model.casting.vertices, model.casting.faces
            else:
                continue
            res = state.contacts[pair.name]
            out = trimesh.Trimesh(vertices, faces, process=False)
            if len(res.pressure_pa) != len(out.faces):
                continue
            out.face_attributes["pressure_pa"] = np.asarray(res.pressure_pa, dtype=np.float64)
            name = f"frame{k:04d}_{pair.name}.ply"
            out.export(folder / name, include_attributes=True)
            written.append(name)
    return written


def write_stress(knee: KneeModel, result: SimulationResult, frames, folder: Path) -> pd.DataFrame:
    """Finite-element contacts: the von Mises stress of the deformable part (insert, button) at
    the chosen frames, one ``.vtu`` per pair and frame (tetrahedra in the casting body's frame, m;
    cell ``von_mises_pa``, point ``displacement_m``) and a table row per pair and frame (peak,
    99th percentile by volume and mean von Mises, Pa)."""
    rows = []
    for k in frames:
        state = result.states[k]
        for pair in knee.contacts:
            model = pair.model
            if not hasattr(model, "von_mises"):
                continue
            res = state.contacts[pair.name]
            stress = model.von_mises(res)
            displacement = model.vertex_displacement(res)
            from ..meshio import save_vtu_tetrahedra
            name = f"frame{k:04d}_{pair.name}.vtu"
            save_vtu_tetrahedra(folder / name, model.points_m, model.elements,
                                cell_data={"von_mises_pa": stress}, point_data={"displacement_m": displacement})
            volume = np.abs(np.einsum("ij,ij->i", np.cross(
                model.points_m[model.elements[:, 1]] - model.points_m[model.elements[:, 0]],
                model.points_m[model.elements[:, 2]] - model.points_m[model.elements[:, 0]]),
                model.points_m[model.elements[:, 3]] - model.points_m[model.elements[:, 0]])) / 6
            order = np.argsort(stress)
            cumulative = np.cumsum(volume[order])
            p99 = float(stress[order][np.searchsorted(cumulative, 0.99 * cumulative[-1])])
            rows.append({**result.labels[k], "frame": int(k), "contact": pair.name, "file": name,
                         "von_mises_max_pa": float(stress.max()), "von_mises_p99_pa": p99,
                         "von_mises_mean_pa": float((stress * volume).sum() / volume.sum())})
    return pd.DataFrame(rows)


#: the outputs of a knee simulation that depend on its settings (frames, contact model) or its
#: frames (a motion needs times): an earlier run's that a new run does not write are removed
#: (staged_directory)
OPTIONAL_OUTPUTS = ("pressure/*.ply", "stress.csv", "stress/*.vtu", "kinematics.mot")


def _knee_section(config_section: dict | None) -> dict:
    section = dict(config_section or {})
    allowed = {"contact", "activation", "gravity", "step_deg", "equilibrium", "pressure_frames", "posture",
               "grid_spacing_m", "fe", "derived_meshes", "stress_frames"}
    unknown = sorted(set(section) - allowed)
    if unknown:
        raise InputError(None, f"knee config: {', '.join(unknown)}", f"only {', '.join(sorted(allowed))}")
    for key, low, high, meaning in (("activation", 0.0, 1.0, "a muscle activation, 0-1"),
                                    ("step_deg", 1e-3, 30.0, "a flexion step in deg, above 0 and at most 30"),
                                    ("grid_spacing_m", 1e-5, 5e-3, "a distance-grid spacing in metres, at most 0.005")):
        value = section.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                  or not low <= value <= high):
            raise InputError(None, f"knee.{key}", meaning, repr(value))
    if "gravity" in section and not isinstance(section["gravity"], bool):
        raise InputError(None, "knee.gravity", "true or false", repr(section["gravity"]))
    contact = section.get("contact")
    if contact is not None:
        values = contact.values() if isinstance(contact, dict) else [contact]
        bad = [v for v in values if not isinstance(v, str) or v not in CONTACT_MODELS]
        if bad:
            raise InputError(None, "knee.contact", f"one of {', '.join(CONTACT_MODELS)}, for every pair or per pair "
                             "role or name", repr(contact))
    return section


def run_simulation(model_path, out_dir, simulation: str, geometry_dir=None, contact: str = "ef",
                   config_section: dict | None = None, **kwargs) -> dict:
    """Build the knee from ``model_path`` (an ``.osim`` knee) and run ``simulation``
    (``passive-flexion`` with ``max_flexion_deg``; ``laxity`` with ``test``, ``flexion_deg``,
    ``loads``); write the files into ``out_dir``; return the QC summary."""
    section = _knee_section(config_section)
    model_path = Path(model_path)
    if not model_path.is_file():
        raise InputError(model_path, "--model", "an existing .osim knee model", "no such file")
    if model_path.suffix.lower() != ".osim":
        raise InputError(model_path, "--model", "an .osim knee (assembled knee files are not supported yet)",
                         model_path.suffix)
    contact = section.get("contact", contact)
    t0 = time.perf_counter()
    knee = knee_from_osim(model_path, contact=contact, geometry_dir=geometry_dir,
                          posture=section.get("posture"),
                          contact_settings={"grid_spacing_m": section.get("grid_spacing_m", 0.5e-3)},
                          fe_settings=section.get("fe"), derived_meshes=section.get("derived_meshes"))
    build_s = time.perf_counter() - t0
    eq = equilibrium_settings(section.get("equilibrium"), "knee.equilibrium")
    activation = float(section.get("activation", 0.02))
    if not (0.0 <= activation <= 1.0):
        raise InputError(None, "knee.activation", "a muscle activation between 0 and 1", activation)
    try:
        if simulation == "passive-flexion":
            result = passive_flexion(knee, kwargs["max_flexion_deg"], step_deg=float(section.get("step_deg", 2.0)),
                                     activation=activation, gravity=bool(section.get("gravity", True)),
                                     settings=eq)
        elif simulation == "laxity":
            result = laxity_test(knee, kwargs["test"], kwargs["flexion_deg"], kwargs["loads"],
                                 activation=activation, gravity=bool(section.get("gravity", False)), settings=eq)
        else:
            raise InputError(None, "simulation", "passive-flexion or laxity", simulation)
    except EquilibriumError as exc:
        raise InputError(model_path, "equilibrium", "converged secondary coordinates at every frame",
                         str(exc)) from None
    kin = kinematics_table(knee, result)
    forces = forces_table(knee, result)
    frames = section.get("pressure_frames")
    if frames is None:   # last frame and the frame of peak total contact force
        total = forces[[c for c in forces.columns if c.endswith("_total_N")]].sum(axis=1)
        frames = sorted({len(result.states) - 1, int(total.idxmax())})
    qc = {
        "simulation": result.name,
        "model": str(model_path), "contact": contact,
        "secondary_coordinates": knee.secondary,
        "muscles": knee.muscles, "ligament_bundles": list(knee.strands.bundles),
        "skipped_model_elements": knee.osim.skipped,
        "frames": len(result.states),
        "converged": [bool(s.converged) for s in result.states],
        "iterations": [int(s.iterations) for s in result.states],
        "max_abs_residual": [float(np.max(np.abs(s.residual))) for s in result.states],
        "residual_units": "N for translational, N m for rotational coordinates",
        "seconds_per_frame": result.seconds,
        "model_build_s": build_s,
        "input_checks": knee.validation,
        "assumptions": knee.validation.get("assumptions", []),
        "equilibrium_settings": {k: getattr(eq, k) for k in eq.__dataclass_fields__},
        "activation": activation,
        "pressure_frames": [int(f) for f in frames],
        "provenance": provenance(section, {"model": model_path}),
    }
    with staged_directory(out_dir, subdirs=("pressure",), owned=OPTIONAL_OUTPUTS) as tmp:
        kin.to_csv(tmp / "kinematics.csv", index=False, float_format="%.9g")
        forces.to_csv(tmp / "forces.csv", index=False, float_format="%.6g")
        qc["pressure_maps"] = write_pressure_maps(knee, result, frames, tmp / "pressure")
        if any(pair.kind == "fe" for pair in knee.contacts):
            stress_frames = section.get("stress_frames", frames)
            stress = write_stress(knee, result, [int(f) for f in stress_frames], tmp / "stress")
            stress.to_csv(tmp / "stress.csv", index=False, float_format="%.6g")
            qc["stress_frames"] = [int(f) for f in stress_frames]
        write_json(tmp / "qc.json", qc)
    return qc
