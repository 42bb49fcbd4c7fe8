"""Synthetic, seeded motion trials of the demo subject, from the generic lower-limb model.

:func:`generate_demo_trials` writes under ``out_dir``::

    static.trc                         2 s quiet standing (default pose, sub-millimetre sway)
    knee_extension.trc                 seated right knee extension, 90 -> 0 -> 90 deg in 4 s
    knee_extension_truth.sto           its true coordinates (radians / metres)
    lunge.trc                          single-leg lunge (squat) on the right leg, 0 -> 70 -> 0 deg in 3 s
    lunge_grf.mot                      ground reaction under the right foot (OpenSim GRF columns)
    lunge_external_loads.xml           OpenSim 4 ExternalLoads (version 40000) applying it to calcn_r
    truth/<trial>_coordinates.sto      true coordinates of every trial (all model coordinates)
    truth/segment_lengths.json         true segment lengths of the generic model at this height
    truth/trials.json                  the summary returned by generate_demo_trials

Conventions: the model's ground frame (x anterior, y up, z to the right), floor at y = 0 (the
calcaneus origin of the default standing pose). Markers are written in millimetres (TRC); every
other file is SI. Marker noise is white Gaussian, SD 0.5 mm per axis; the soft-tissue artefact
(STA) is a displacement of every thigh (femur_r, patella_r) and shank (tibia_r) marker, fixed in
its segment's frame, of a few millimetres, proportional to knee flexion plus a slow (0.3 Hz)
oscillation. The same seed gives byte-identical files.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..ms.generic_model import load_generic_model
from ..ms.kinematics import body_transforms, coordinate_values, default_coordinates, marker_positions
from ..ms.motion_io import write_storage

__all__ = ["generate_demo_trials", "write_trc", "write_external_loads", "ground_reaction_from_motion",
           "segment_lengths", "GRAVITY"]

GRAVITY = np.array([0.0, -9.80665, 0.0])
NOISE_SD_M = 0.5e-3
GRF_COLUMNS = ["ground_force_vx", "ground_force_vy", "ground_force_vz",
               "ground_force_px", "ground_force_py", "ground_force_pz",
               "ground_torque_x", "ground_torque_y", "ground_torque_z"]
_STA_BODIES = {"femur_r": (2.0e-3, 5.0e-3), "patella_r": (2.0e-3, 5.0e-3), "tibia_r": (1.5e-3, 4.0e-3)}


# ---------------------------------------------------------------------------------------------
# writers
# ---------------------------------------------------------------------------------------------

def _atomic_write_text(path: Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", newline="\n") as handle:
            handle.write(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_trc(path, time_s, names, positions_m) -> Path:
    """Write markers (``positions_m`` (n_frames, n_markers, 3), metres) as an OpenSim TRC in mm.

    Tab-separated, header ``PathFileType 4 (X/Y/Z)``; NaN samples are written as blank cells.
    Written atomically (temporary name, then rename).
    """
    path = Path(path)
    time_s = np.asarray(time_s, dtype=float).reshape(-1)
    pos = np.asarray(positions_m, dtype=float)
    names = [str(n) for n in names]
    if pos.shape != (time_s.size, len(names), 3):
        raise ValueError(f"positions_m has shape {pos.shape}, expected ({time_s.size}, {len(names)}, 3)")
    if time_s.size > 1:
        rate = (time_s.size - 1) / (time_s[-1] - time_s[0])
    else:
        rate = 1.0
    rate_txt = f"{rate:.6g}"
    n, m = time_s.size, len(names)
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{rate_txt}\t{rate_txt}\t{n}\t{m}\tmm\t{rate_txt}\t1\t{n}",
             "\t".join(["Frame#", "Time"] + [cell for name in names for cell in (name, "", "")]),
             "\t".join(["", ""] + [f"{a}{i + 1}" for i in range(m) for a in "XYZ"]),
             ""]
    mm = pos * 1e3
    for k in range(n):
        cells = [str(k + 1), f"{time_s[k]:.6f}"]
        for v in mm[k].reshape(-1):
            cells.append("" if not np.isfinite(v) else f"{v:.4f}")
        lines.append("\t".join(cells))
    return _atomic_write_text(path, "\n".join(lines) + "\n")


def write_external_loads(path, datafile: str, body: str = "calcn_r", name: str = "right_foot",
                         force_prefix: str = "ground_force_v", point_prefix: str = "ground_force_p",
                         torque_prefix: str = "ground_torque_") -> Path:
    """OpenSim 4 (document version 40000) ExternalLoads: one force applied to ``body``, in ground."""
    text = f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
\t<ExternalLoads name="externalloads">
\t\t<objects>
\t\t\t<ExternalForce name="{name}">
\t\t\t\t<appliesForce>true</appliesForce>
\t\t\t\t<applied_to_body>{body}</applied_to_body>
\t\t\t\t<force_expressed_in_body>ground</force_expressed_in_body>
\t\t\t\t<point_expressed_in_body>ground</point_expressed_in_body>
\t\t\t\t<force_identifier>{force_prefix}</force_identifier>
\t\t\t\t<point_identifier>{point_prefix}</point_identifier>
\t\t\t\t<torque_identifier>{torque_prefix}</torque_identifier>
\t\t\t\t<data_source_name>Unassigned</data_source_name>
\t\t\t</ExternalForce>
\t\t</objects>
\t\t<groups />
\t\t<datafile>{datafile}</datafile>
\t</ExternalLoads>
</OpenSimDocument>
"""
    return _atomic_write_text(Path(path), text)


def _write_json(path: Path, payload) -> Path:
    return _atomic_write_text(path, json.dumps(payload, indent=2) + "\n")


# ---------------------------------------------------------------------------------------------
# kinematic helpers
# ---------------------------------------------------------------------------------------------

def _q_matrix(model, n: int, overrides: dict) -> np.ndarray:
    """(n, n_coords) from the defaults, with ``overrides`` {name: scalar or (n,)}."""
    d = default_coordinates(model)
    q = np.tile([d[c] for c in model.coordinate_names], (n, 1)).astype(float)
    for name, v in overrides.items():
        q[:, model.coordinate_names.index(name)] = v
    return q


def _full_q(model, q: np.ndarray) -> np.ndarray:
    """Coordinates with the dependent (coupled) ones computed, in model order."""
    values, _ = coordinate_values(model, q)
    return np.column_stack([np.broadcast_to(values[c], (q.shape[0],)) for c in model.coordinate_names])


def _com(model, poses: dict) -> tuple[np.ndarray, dict]:
    """Whole-body COM (n, 3) and every body's COM (n, 3)."""
    coms, total, msum = {}, 0.0, 0.0
    for name, body in model.bodies.items():
        if not body.mass:
            continue
        T = poses[name]
        c = np.einsum("nij,j->ni", T[:, :3, :3], np.asarray(body.mass_center, float)) + T[:, :3, 3]
        coms[name] = c
        total = total + body.mass * c
        msum += body.mass
    return total / msum, coms


def ground_reaction_from_motion(model, time_s, q, floor_y: float = 0.0) -> np.ndarray:
    """GRF table (n, 9) in :data:`GRF_COLUMNS` order consistent with the whole-body motion.

    Force ``F = sum_i m_i (a_i - g)`` (a_i: each body's COM acceleration, second differences of its
    trajectory, ``np.gradient`` 2nd-order edges); point: the intersection with the floor of the line
    through the whole-body COM along F (so F has no moment about the COM); free moment zero.
    """
    time_s = np.asarray(time_s, float)
    poses = body_transforms(model, q)
    com, coms = _com(model, poses)
    F = np.zeros((time_s.size, 3))
    for name, c in coms.items():
        v = np.gradient(c, time_s, axis=0, edge_order=2)
        a = np.gradient(v, time_s, axis=0, edge_order=2)
        F += model.bodies[name].mass * (a - GRAVITY)
    lam = (com[:, 1] - floor_y) / F[:, 1]
    P = com - lam[:, None] * F
    P[:, 1] = floor_y
    return np.column_stack([F, P, np.zeros_like(F)])


def segment_lengths(model) -> dict:
    """Joint-centre distances of the model at its default pose (metres)."""
    P = body_transforms(model)
    o = {b: P[b][:3, 3] for b in P}
    d = lambda a, b: float(np.linalg.norm(o[a] - o[b]))   # noqa: E731
    return {
        "pelvis_width_hip_centres_m": d("femur_r", "femur_l"),
        "thigh_r_hip_to_knee_m": d("femur_r", "tibia_r"),
        "shank_r_knee_to_ankle_m": d("tibia_r", "talus_r"),
        "foot_r_calcn_to_toes_m": d("calcn_r", "toes_r"),
        "thigh_l_hip_to_knee_m": d("femur_l", "tibia_l"),
        "shank_l_knee_to_ankle_m": d("tibia_l", "talus_l"),
        "foot_l_calcn_to_toes_m": d("calcn_l", "toes_l"),
        "pelvis_to_lumbar_m": d("pelvis", "torso"),
        "definition": "distances between joint-centre origins (hip = femur origin, knee = tibia origin, "
                      "ankle = talus origin, mtp = toes origin) at the model's default pose",
    }


def _sta(model, q, rng, knee_ref_rad: float, time_s) -> np.ndarray:
    """Soft-tissue artefact displacement (n, n_markers, 3), ground frame, metres."""
    poses = body_transforms(model, q)
    n = q.shape[0]
    kf = q[:, model.coordinate_names.index("knee_flex_r")] / knee_ref_rad
    out = np.zeros((n, len(model.markers), 3))
    for i, mk in enumerate(model.markers.values()):
        if mk.body not in _STA_BODIES:
            continue
        lo, hi = _STA_BODIES[mk.body]
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        amp = rng.uniform(lo, hi)
        phase = rng.uniform(0, 2 * np.pi)
        local = amp * (kf[:, None] * u + 0.25 * np.sin(2 * np.pi * 0.3 * time_s + phase)[:, None] * w)
        out[:, i] = np.einsum("nij,nj->ni", poses[mk.body][:, :3, :3], local)
    return out


def _rot_err(R, R0):
    E = np.einsum("ji,njk->nik", R0, R)
    return 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=1)


def _pelvis_for_foot(model, q, target_T):
    """Set the pelvis 6 DOF (closed form) so that calcn_r has the pose ``target_T``."""
    cn = model.coordinate_names
    q = q.copy()
    for c in ("pelvis_tilt", "pelvis_list", "pelvis_rot", "pelvis_tx", "pelvis_ty", "pelvis_tz"):
        q[:, cn.index(c)] = 0.0
    rel = body_transforms(model, q)["calcn_r"]            # calcn_r in the pelvis frame
    inv = np.linalg.inv(rel)
    Tp = target_T[None] @ inv                              # pelvis in ground
    R = Tp[:, :3, :3]                                      # R = Rz(tilt) Rx(list) Ry(rot)
    q[:, cn.index("pelvis_list")] = np.arcsin(np.clip(R[:, 2, 1], -1, 1))
    q[:, cn.index("pelvis_rot")] = np.arctan2(-R[:, 2, 0], R[:, 2, 2])
    q[:, cn.index("pelvis_tilt")] = np.arctan2(-R[:, 0, 1], R[:, 1, 1])
    q[:, cn.index("pelvis_tx")] = Tp[:, 0, 3]
    q[:, cn.index("pelvis_ty")] = Tp[:, 1, 3]
    q[:, cn.index("pelvis_tz")] = Tp[:, 2, 3]
    return q


def _solve_stance(model, q, target_T: np.ndarray, com_z: float, iters: int = 40) -> np.ndarray:
    """Pelvis (closed form) keeps calcn_r at ``target_T``; subt_angle_r, hip_add_r and hip_rot_r
    (vectorised Newton, finite differences) keep the whole-body COM at ``z = com_z`` (over the
    stance foot) and the pelvis level (list 0) and facing forward (rotation 0)."""
    cn = model.coordinate_names
    idx = [cn.index(c) for c in ("subt_angle_r", "hip_add_r", "hip_rot_r")]
    jl, jr = cn.index("pelvis_list"), cn.index("pelvis_rot")

    def err(qq):
        qq = _pelvis_for_foot(model, qq, target_T)
        com = _com(model, body_transforms(model, qq))[0]
        return np.column_stack([com[:, 2] - com_z, qq[:, jl], qq[:, jr]])

    q = q.copy()
    for _ in range(iters):
        e = err(q)
        if np.abs(e).max() < 1e-10:
            break
        J = np.empty((q.shape[0], 3, 3))
        for k, j in enumerate(idx):
            qp = q.copy()
            qp[:, j] += 1e-6
            J[:, :, k] = (err(qp) - e) / 1e-6
        dx = np.linalg.solve(J, -e[:, :, None])[:, :, 0]
        q[:, idx] += np.clip(dx, -0.1, 0.1)
    else:
        raise RuntimeError(f"lunge stance solve did not converge (error {np.abs(e).max():.3g})")
    q = _pelvis_for_foot(model, q, target_T)
    P = body_transforms(model, q)["calcn_r"]
    if np.abs(P - target_T[None]).max() > 1e-9:
        raise RuntimeError("lunge: the stance foot moved")
    return q


# ---------------------------------------------------------------------------------------------
# trials
# ---------------------------------------------------------------------------------------------

def generate_demo_trials(out_dir, seed: int = 0, mass_kg: float = 75.0, height_m: float = 1.75,
                         rate_hz: float = 100.0) -> dict:
    """Write the static, seated knee-extension and single-leg lunge trials; return their summary."""
    out = Path(out_dir)
    truth = out / "truth"
    model = load_generic_model(mass_kg=mass_kg, height_m=height_m, secondary="coupled")
    names = list(model.markers)
    cn = model.coordinate_names
    deg = np.pi / 180.0
    scale = height_m / 1.75
    summary: dict = {"seed": int(seed), "mass_kg": float(mass_kg), "height_m": float(height_m),
                     "rate_hz": float(rate_hz), "model": "kneeflow generic lower-limb model (secondary='coupled')",
                     "marker_names": names, "trials": {}, "choices": []}
    choices = summary["choices"]
    choices += [
        "ground frame of the model: x anterior, y up, z right; floor at y = 0 (calcn_r origin when standing)",
        f"marker noise: white Gaussian, SD {NOISE_SD_M * 1e3} mm per axis, independent per sample",
        "soft-tissue artefact on femur_r/patella_r (2-5 mm) and tibia_r (1.5-4 mm) markers: a displacement "
        "fixed in the segment frame, random direction per marker, amplitude x knee_flex/reference angle "
        "plus 0.25 x amplitude x sin(2 pi 0.3 Hz t + random phase); no STA in the static trial",
        "random streams: numpy default_rng([seed, trial index]) (static 0, knee extension 1, lunge 2)",
        "truth coordinates: all model coordinates, dependent (coupled) knee/patella ones computed, radians/metres",
    ]

    def trial_time(duration):
        n = int(round(duration * rate_hz)) + 1
        return np.arange(n) / rate_hz

    def emit(trial, t, q, rng, sta_ref):
        qf = _full_q(model, q)
        pos = marker_positions(model, q)
        if sta_ref is not None:
            pos = pos + _sta(model, q, rng, sta_ref, t)
        pos = pos + rng.normal(scale=NOISE_SD_M, size=pos.shape)
        trc = write_trc(out / f"{trial}.trc", t, names, pos)
        sto = write_storage(truth / f"{trial}_coordinates.sto", t, cn, qf, in_degrees=False,
                            name=f"{trial}_truth")
        info = {"trc": str(trc), "truth_coordinates": str(sto), "rate_hz": float(rate_hz),
                "n_frames": int(t.size), "duration_s": float(t[-1] - t[0])}
        summary["trials"][trial] = info
        return info, qf

    # 1. static: quiet standing with sub-millimetre sway of the whole body
    rng = np.random.default_rng([seed, 0])
    t = trial_time(2.0)
    d = default_coordinates(model)
    ph = rng.uniform(0, 2 * np.pi, size=2)
    q = _q_matrix(model, t.size, {
        "pelvis_tx": d["pelvis_tx"] + 0.4e-3 * np.sin(2 * np.pi * 0.35 * t + ph[0]),
        "pelvis_tz": d["pelvis_tz"] + 0.3e-3 * np.sin(2 * np.pi * 0.25 * t + ph[1])})
    emit("static", t, q, rng, None)
    choices.append("static: default pose, whole-body sway of the pelvis translation 0.4 mm (x, 0.35 Hz) "
                   "and 0.3 mm (z, 0.25 Hz)")

    # 2. seated knee extension
    rng = np.random.default_rng([seed, 1])
    t = trial_time(4.0)
    knee = 90 * deg * 0.5 * (1 + np.cos(2 * np.pi * t / 4.0))
    seat = {"hip_flex_r": 90 * deg, "hip_flex_l": 90 * deg, "knee_flex_l": 90 * deg}
    q90 = _q_matrix(model, 1, dict(seat, knee_flex_r=90 * deg, pelvis_ty=0.0))
    low = marker_positions(model, q90)[0][:, 1].min()
    pelvis_ty = 0.03 * scale - low
    q = _q_matrix(model, t.size, dict(seat, knee_flex_r=knee, pelvis_ty=pelvis_ty))
    info, qf = emit("knee_extension", t, q, rng, 90 * deg)
    info["truth"] = str(write_storage(out / "knee_extension_truth.sto", t, cn, qf, name="knee_extension_truth"))
    choices.append("knee_extension: pelvis fixed upright (tilt 0) at a height where the lowest foot marker "
                   "clears the floor by 3 cm (scaled) at 90 deg; hips 90 deg, left knee 90 deg; right knee "
                   "90 (1 + cos(2 pi t / 4 s)) / 2 deg, 4 s; STA reference angle 90 deg")

    # 3. single-leg lunge (squat) on the right leg
    rng = np.random.default_rng([seed, 2])
    T_dur = 3.0
    t = trial_time(T_dur)
    s = 0.5 * (1 - np.cos(2 * np.pi * t / T_dur))
    stand = _q_matrix(model, 1, {})
    P0 = body_transforms(model, stand)
    target_T = P0["calcn_r"][0]
    m0 = marker_positions(model, stand)[0]
    heel, toe = m0[names.index("R.Heel")], m0[names.index("R.Toe")]
    com_z = 0.5 * (heel[2] + toe[2])
    q = _q_matrix(model, t.size, {"knee_flex_r": 70 * deg * s, "ankle_flex_r": 25 * deg * s,
                                  "hip_flex_r": 80 * deg * s, "hip_flex_l": 10 * deg,
                                  "knee_flex_l": 75 * deg, "hip_add_r": 0.0})
    q = _solve_stance(model, q, target_T, com_z)
    grf = ground_reaction_from_motion(model, t, q, floor_y=0.0)
    info, qf = emit("lunge", t, q, rng, 70 * deg)
    info["grf"] = str(write_storage(out / "lunge_grf.mot", t, GRF_COLUMNS, grf, name="lunge_grf"))
    info["external_loads"] = str(write_external_loads(out / "lunge_external_loads.xml", "lunge_grf.mot"))
    info["peak_knee_flex_deg"] = float(q[:, cn.index("knee_flex_r")].max() / deg)
    info["peak_hip_flex_deg"] = float(q[:, cn.index("hip_flex_r")].max() / deg)
    info["peak_ankle_flex_deg"] = float(q[:, cn.index("ankle_flex_r")].max() / deg)
    info["mean_vertical_grf_over_bw"] = float(grf[:, 1].mean() / (mass_kg * -GRAVITY[1]))
    info["peak_vertical_grf_over_bw"] = float(grf[:, 1].max() / (mass_kg * -GRAVITY[1]))
    choices.append("lunge: single-leg stance on the right foot, calcn_r held at its standing pose (flat, "
                   "on the floor); right knee 70 s(t), ankle dorsiflexion 25 s(t) deg, s = (1 - cos(2 pi t/3 s))/2; "
                   "hip flexion 80 s(t) deg; pelvis 6 DOF solved in closed form so the foot stays put, and "
                   "subt_angle_r, hip_add_r, hip_rot_r per frame so the whole-body COM stays above the "
                   "heel-toe midline (z) with the pelvis level and facing forward; COM x is free; left leg lifted (hip 10, knee 75 deg)")
    choices.append("lunge GRF: F = sum_i m_i (a_com_i - g), accelerations by np.gradient (2nd order) of each "
                   "body's COM; point = floor intersection of the line through the whole-body COM along F; "
                   "free moment 0; applied to calcn_r, force and point expressed in ground")

    lengths = dict(segment_lengths(model), mass_kg=float(mass_kg), height_m=float(height_m))
    summary["segment_lengths"] = str(_write_json(truth / "segment_lengths.json", lengths))
    summary["out_dir"] = str(out)
    _write_json(truth / "trials.json", summary)
    return summary
