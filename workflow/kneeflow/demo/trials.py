"""Synthetic, seeded motion trials of the demo subject, from the generic lower-limb model.

:func:`generate_demo_trials` writes under ``out_dir``::

    static.trc                         2 s quiet standing (default pose, sub-millimetre sway)
    knee_extension.trc                 seated right knee extension, 90 -> 0 -> 90 deg in 4 s
    knee_extension_truth.sto           its true coordinates (radians / metres)
    lunge.trc                          stationary lunge (split squat), right leg in front, right knee
                                       0 -> 60 -> 0 deg in 3 s, both feet on the floor
    lunge_grf.mot                      ground reactions of two force plates, right foot (ground_force_*)
                                       and left foot (1_ground_force_*), OpenSim GRF columns
    lunge_external_loads.xml           OpenSim 4 ExternalLoads (version 40000) applying them to calcn_r
                                       and calcn_l
    truth/<trial>_coordinates.sto      true coordinates of every trial (all model coordinates)
    truth/segment_lengths.json         true segment lengths of the generic model at this height
    truth/trials.json                  the summary returned by generate_demo_trials

Conventions: the model's ground frame (x anterior, y up, z to the right), floor at y = 0 (the
calcaneus origin of the default standing pose). Markers are written in millimetres (TRC); every
other file is SI. Marker noise is white Gaussian, SD 0.5 mm per axis; the soft-tissue artefact
(STA) is a displacement of every thigh (femur_r, patella_r) and shank (tibia_r) marker, fixed in
its segment's frame, of a few millimetres, proportional to knee flexion plus a slow (0.3 Hz)
oscillation. The same seed gives byte-identical files.

The lunge's ground reactions are dynamically consistent with its kinematics and the model's
segment masses: the external wrench is the one the model's own inverse dynamics needs (no
residual force or moment on the pelvis for the true motion), shared between the feet as described
in :func:`ground_reaction_from_motion`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..ms.generic_model import load_generic_model
from ..ms.kinematics import (axis_rotation, body_transforms, coordinate_values, default_coordinates,
                             marker_positions)
from ..ms.motion_io import write_storage

__all__ = ["generate_demo_trials", "write_trc", "write_external_loads", "ground_reaction_from_motion",
           "whole_body_wrench", "segment_lengths", "GRAVITY", "LUNGE"]

GRAVITY = np.array([0.0, -9.80665, 0.0])
NOISE_SD_M = 0.5e-3
GRF_COLUMNS = ["ground_force_vx", "ground_force_vy", "ground_force_vz",
               "ground_force_px", "ground_force_py", "ground_force_pz",
               "ground_torque_x", "ground_torque_y", "ground_torque_z"]
_STA_BODIES = {"femur_r": (2.0e-3, 5.0e-3), "patella_r": (2.0e-3, 5.0e-3), "tibia_r": (1.5e-3, 4.0e-3)}
#: The stationary lunge (angles in degrees, (start, depth) pairs ramped by the lunge profile s(t)).
LUNGE = {
    "duration_s": 3.0, "hold_s": 0.25, "descent_s": 1.1, "bottom_s": 0.3,
    "knee_flex_r_deg": 60.0,                 # front knee 0 -> 60 deg (the demo knee: see the note below LUNGE)
    "ankle_flex_r_deg": (-26.0, 5.0),        # front shank inclined back (upright split stance) -> forward
    "pelvis_tilt_deg": (-5.0, -5.0),         # negative = anterior tilt
    "lumbar_ext_deg": (0.0, 0.0),            # negative = flexion
    "step_m": 0.85,                          # rear foot behind the front one (at 1.75 m stature)
    "rear_heel_lift_deg": (30.0, 60.0),      # rear foot on its metatarsal heads
    "front_cop_fraction": 0.45,              # nominal front-foot CoP along heel -> toe (COM z target)
    "cop_box_m": (0.025, 0.018),             # CoP bounds, +- x (rear foot) and +- z (both feet)
}
# Depth 60 deg (was 90): the demo's assembled TKR knee loses its patellofemoral mechanics above
# ~75 deg under load (the quadriceps' flexion moment arm falls from 4.1 cm at 60 deg to 1.5 cm at
# 90 deg and the equilibrium stops converging at 80 deg with 1.2 kN of quadriceps; DM.osim keeps
# 2.9 cm), so a deeper weight-bearing lunge cannot be simulated on it (open, knee-model issue)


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
                         torque_prefix: str = "ground_torque_", forces=None) -> Path:
    """OpenSim 4 (document version 40000) ExternalLoads, forces and points expressed in ground.

    One force applied to ``body`` by default; ``forces``: a list of dicts with the keys ``name``,
    ``body``, ``force_prefix``, ``point_prefix`` and ``torque_prefix`` gives one ExternalForce
    each (e.g. two force plates)."""
    if forces is None:
        forces = [dict(name=name, body=body, force_prefix=force_prefix, point_prefix=point_prefix,
                       torque_prefix=torque_prefix)]
    items = []
    for f in forces:
        items.append(f"""\t\t\t<ExternalForce name="{f['name']}">
\t\t\t\t<appliesForce>true</appliesForce>
\t\t\t\t<applied_to_body>{f['body']}</applied_to_body>
\t\t\t\t<force_expressed_in_body>ground</force_expressed_in_body>
\t\t\t\t<point_expressed_in_body>ground</point_expressed_in_body>
\t\t\t\t<force_identifier>{f['force_prefix']}</force_identifier>
\t\t\t\t<point_identifier>{f['point_prefix']}</point_identifier>
\t\t\t\t<torque_identifier>{f['torque_prefix']}</torque_identifier>
\t\t\t\t<data_source_name>Unassigned</data_source_name>
\t\t\t</ExternalForce>
""")
    text = ("""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
\t<ExternalLoads name="externalloads">
\t\t<objects>
""" + "".join(items) + f"""\t\t</objects>
\t\t<groups />
\t\t<datafile>{datafile}</datafile>
\t</ExternalLoads>
</OpenSimDocument>
""")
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


# ---------------------------------------------------------------------------------------------
# ground reactions from the model's inverse dynamics
# ---------------------------------------------------------------------------------------------

#: Joint-moment scales (N m) of the load-sharing objective of :func:`ground_reaction_from_motion`,
#: per leg coordinate (both sides): about the moment that the generic model's muscles supply at
#: moderate activation in a deep lunge. Hip rotation, hip ab/adduction and subtalar are the weak
#: directions of the model (few muscles, short moment arms; the gluteus maximus loses most of its
#: extension arm beyond 70 deg of hip flexion), hence the small scales.
LOAD_SHARING_SCALES_NM = {"hip_flex": 150.0, "hip_add": 50.0, "hip_rot": 15.0, "knee_flex": 150.0,
                          "ankle_flex": 150.0, "subt_angle": 10.0}
#: ... and of each foot's free moment about the vertical (N m).
FREE_MOMENT_SCALE_NM = 20.0


def _load_maps(model, time_s, q, bodies):
    """Inverse dynamics of the motion without loads, ``tau0`` (n, c), and for every body in
    ``bodies`` the generalized forces of a unit ground-frame wrench on it, ``J[body]`` (n, c, 6):
    columns force x, y, z at the ground origin, then moment x, y, z. Inverse dynamics is linear in
    the loads, ``tau = tau0 - sum_b J[b] w_b``. Unfiltered coordinates, quintic-spline derivatives
    (:func:`kneeflow.ms.inverse_dynamics.inverse_dynamics` with ``cutoff_hz=None``)."""
    import pybullet as p

    from ..ms.inverse_dynamics import AppliedLoad, inverse_dynamics
    from ..ms.multibody import build_multibody

    n = len(time_s)
    client = p.connect(p.DIRECT)
    try:
        mb = build_multibody(model, client)

        def run(loads):
            return inverse_dynamics(model, time_s, q, loads, cutoff_hz=None, multibody=mb).generalized_forces

        tau0 = run(None)
        maps = {}
        for body in bodies:
            J = np.empty(tau0.shape + (6,))
            for k in range(6):
                unit = np.zeros((n, 6))
                unit[:, k] = 1.0
                load = AppliedLoad(body=body, force=unit[:, :3], point=np.zeros((n, 3)), torque=unit[:, 3:],
                                   name=f"unit_{k}")
                J[:, :, k] = tau0 - run([load])
            maps[body] = J
    finally:
        p.disconnect(client)
    return tau0, maps


def _wrench_from_maps(model, tau0, J):
    """The ground-frame wrench whose generalized forces on the ground joint's six coordinates are
    those of the unloaded motion (every body moves rigidly with the pelvis along them, so any
    body's map ``J`` gives the same wrench)."""
    from ..ms.inverse_dynamics import _ground_coordinates

    cols = [model.coordinate_names.index(c) for c in _ground_coordinates(model)]
    w = np.linalg.solve(J[:, cols, :], tau0[:, cols][:, :, None])[:, :, 0]
    return w[:, :3], w[:, 3:]


def whole_body_wrench(model, time_s, q) -> tuple[np.ndarray, np.ndarray]:
    """External force (n, 3, N) and moment about the ground origin (n, 3, N m) that the motion needs,
    from the model's inverse dynamics: the wrench the ground must apply so that inverse dynamics
    leaves no residual force or moment on the pelvis. ``q``: every coordinate in model order
    (dependent ones are recomputed from their independents)."""
    qf = _full_q(model, np.asarray(q, float))
    body = next(b for b, m in model.bodies.items() if m.mass > 0)
    tau0, maps = _load_maps(model, np.asarray(time_s, float), qf, [body])
    return _wrench_from_maps(model, tau0, maps[body])


def _foot_constraints(W, bounds, friction, unit):
    """Linear inequalities ``G y >= lo`` on the scaled share ``y`` of foot A (its wrench is
    ``unit * y``, foot B's ``W - unit * y``): CoPs in their boxes, at least 10 % of the vertical
    force on each foot, horizontal forces within ``friction`` x vertical. Wrench order: force x, y,
    z, moment x, y, z about the ground origin; a CoP on the floor y = 0 is ``(M_z / F_y, -M_x / F_y)``."""
    e = np.eye(6)
    G, lo = [], []
    for sign, (box_x, box_z) in ((1.0, bounds[0]), (-1.0, bounds[1])):
        base = np.zeros(6) if sign > 0 else W          # load = base + sign * unit * y

        def add(coef, rhs=0.0):                        # coef . load >= rhs
            G.append(sign * coef * unit)
            lo.append(rhs - coef @ base)

        add(e[5] - box_x[0] * e[1])                    # M_z >= x_lo F_y
        add(box_x[1] * e[1] - e[5])                    # M_z <= x_hi F_y
        add(-e[3] - box_z[0] * e[1])                   # -M_x >= z_lo F_y
        add(box_z[1] * e[1] + e[3])                    # -M_x <= z_hi F_y
        add(e[1], 0.1 * W[1])
        for comp in (0, 2):
            add(friction * e[1] - e[comp])
            add(friction * e[1] + e[comp])
    return np.array(G), np.array(lo)


def ground_reaction_from_motion(model, time_s, q, feet, friction: float = 0.6):
    """Ground reactions under two feet (two force plates) consistent with the whole-body motion.

    ``feet``: two dicts ``{"body", "cop_x": (lo, hi), "cop_z": (lo, hi)}`` (bounds of each foot's
    centre of pressure on the floor y = 0, metres). The whole-body external wrench comes from the
    model's inverse dynamics (:func:`whole_body_wrench`). How it is shared between the feet is
    statically indeterminate in double stance; it is taken, frame by frame, as the share that
    minimises the sum of the squared leg joint moments (inverse dynamics of the motion with the two
    loads), each divided by its :data:`LOAD_SHARING_SCALES_NM` scale, plus the squared free moments
    over :data:`FREE_MOMENT_SCALE_NM` (taken at the middle of each CoP box), with each centre of
    pressure within its bounds, at least 10 % of the vertical force under each foot and horizontal
    forces within ``friction`` x vertical per axis: one convex quadratic programme (OSQP, all frames
    at once). The loads add up to the wrench exactly, so inverse dynamics of the motion with them
    leaves zero residuals on the pelvis. Returns the two tables (n, 9) in :data:`GRF_COLUMNS` order
    (points on the floor, free moment about the vertical) and the wrench (force, moment about the
    ground origin).
    """
    import osqp
    import scipy.sparse as sp

    time_s = np.asarray(time_s, float)
    qf = _full_q(model, np.asarray(q, float))
    n = time_s.size
    bodies = [f["body"] for f in feet]
    tau0, maps = _load_maps(model, time_s, qf, bodies)
    F_tot, M_tot = _wrench_from_maps(model, tau0, maps[bodies[0]])
    if np.any(F_tot[:, 1] <= 0):
        raise ValueError("ground_reaction_from_motion: the motion needs a pull from the floor")
    W = np.column_stack([F_tot, M_tot])
    cn = model.coordinate_names
    kinds = {c: c.rsplit("_", 1)[0] for c in cn if c.endswith(("_r", "_l"))}
    rows = np.array([cn.index(c) for c, k in kinds.items() if k in LOAD_SHARING_SCALES_NM])
    scale = np.array([LOAD_SHARING_SCALES_NM[kinds[cn[i]]] for i in rows])
    JA, JB = maps[bodies[0]], maps[bodies[1]]
    tau_b = tau0 - np.einsum("ncj,nj->nc", JB, W)            # the whole wrench on foot B
    D = JA - JB                                                # moving x from foot B to foot A
    boxes = [[np.broadcast_to(np.asarray(f[k], float), (2,)) for k in ("cop_x", "cop_z")] for f in feet]
    bw = float(np.mean(F_tot[:, 1]))
    unit = np.array([bw, bw, bw, 0.1 * bw, 0.1 * bw, 0.1 * bw])    # scaled variables of order 1
    free = [np.array([-bz.mean(), 0.0, bx.mean(), 0.0, 1.0, 0.0]) / FREE_MOMENT_SCALE_NM for bx, bz in boxes]
    reg = 1e-6
    P_blocks, q_vec, G_blocks, lo = [], [], [], []
    for i in range(n):
        # residuals r = b - A y: scaled joint moments, then the two scaled free moments
        A = np.vstack([D[i][rows] / scale[:, None], -free[0], free[1]]) * unit[None, :]
        b = np.concatenate([tau_b[i][rows] / scale, [0.0, free[1] @ W[i]]])
        P_blocks.append(2.0 * (A.T @ A + reg * np.eye(6)))
        q_vec.append(-2.0 * A.T @ b)
        G, low = _foot_constraints(W[i], boxes, friction, unit)
        G_blocks.append(G)
        lo.append(low)
    G_all = sp.csc_matrix(sp.block_diag(G_blocks))
    lo = np.concatenate(lo)
    prob = osqp.OSQP()
    prob.setup(sp.csc_matrix(sp.block_diag(P_blocks)), np.concatenate(q_vec), G_all, lo,
               np.full(lo.size, np.inf), eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True,
               verbose=False)
    res = prob.solve(raise_error=False)
    if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED or res.x is None:
        raise RuntimeError(f"ground_reaction_from_motion: the load-sharing QP failed ({res.info.status})")
    y = np.asarray(res.x, float)
    if np.min(G_all @ y - lo) < -1e-6:
        raise RuntimeError("ground_reaction_from_motion: the load-sharing QP solution violates its bounds")
    share = unit * y.reshape(n, 6)
    tables = []
    for wrench in (share, W - share):
        F, M = wrench[:, :3], wrench[:, 3:]
        P = np.column_stack([M[:, 2] / F[:, 1], np.zeros(n), -M[:, 0] / F[:, 1]])
        free_moment = M[:, 1] - np.cross(P, F)[:, 1]
        tables.append(np.column_stack([F, P, np.zeros(n), free_moment, np.zeros(n)]))
    return tables[0], tables[1], (F_tot, M_tot)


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
    """Small-angle rotation vector of R relative to R0 (both (n, 3, 3), or R0 (3, 3))."""
    R0 = np.broadcast_to(R0, R.shape)
    E = np.einsum("nji,njk->nik", R0, R)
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


_LUNGE_UNKNOWNS = ("hip_flex_r", "hip_add_r", "hip_rot_r", "subt_angle_r",
                   "hip_flex_l", "hip_add_l", "hip_rot_l", "knee_flex_l", "ankle_flex_l", "subt_angle_l")


def _solve_lunge(model, q, front_T: np.ndarray, rear_T: np.ndarray, tilt: np.ndarray, com_z: np.ndarray,
                 iters: int = 60) -> np.ndarray:
    """Closed-chain split stance, vectorised Newton (finite-difference Jacobian) per frame.

    The pelvis (closed form) keeps calcn_r at ``front_T`` (4, 4); hip_flex_r gives the pelvis
    its (world) tilt ``tilt`` (n,), hip_add_r, hip_rot_r and subt_angle_r keep it level (list 0)
    and facing forward (rotation 0) with the whole-body COM at ``z = com_z`` (n,); the six left-leg
    coordinates put calcn_l at the pose ``rear_T`` (n, 4, 4). The other coordinates are as given.
    """
    cn = model.coordinate_names
    idx = [cn.index(c) for c in _LUNGE_UNKNOWNS]
    jt, jl, jr = (cn.index(c) for c in ("pelvis_tilt", "pelvis_list", "pelvis_rot"))

    def err(qq):
        qq = _pelvis_for_foot(model, qq, front_T)
        poses = body_transforms(model, qq)
        com = _com(model, poses)[0]
        T = poses["calcn_l"]
        return np.column_stack([qq[:, jt] - tilt, qq[:, jl], qq[:, jr], com[:, 2] - com_z,
                                T[:, :3, 3] - rear_T[:, :3, 3], _rot_err(T[:, :3, :3], rear_T[:, :3, :3])])

    q = q.copy()
    k = len(idx)
    for _ in range(iters):
        e = err(q)
        if np.abs(e).max() < 1e-11:
            break
        J = np.empty((q.shape[0], k, k))
        for c, j in enumerate(idx):
            qp = q.copy()
            qp[:, j] += 1e-6
            J[:, :, c] = (err(qp) - e) / 1e-6
        dx = np.linalg.solve(J, -e[:, :, None])[:, :, 0]
        q[:, idx] += np.clip(dx, -0.1, 0.1)
    else:
        raise RuntimeError(f"lunge: the split-stance solve did not converge (error {np.abs(e).max():.3g})")
    q = _pelvis_for_foot(model, q, front_T)
    poses = body_transforms(model, q)
    if np.abs(poses["calcn_r"] - front_T[None]).max() > 1e-9 or np.abs(poses["calcn_l"] - rear_T).max() > 1e-8:
        raise RuntimeError("lunge: a foot moved")
    for c in cn:                                # inverse kinematics keeps coordinates within range
        coord = model.coordinates[c]
        v = q[:, cn.index(c)]
        if not coord.locked and coord.motion_type != "coupled" and (
                v.min() < coord.range[0] - 1e-9 or v.max() > coord.range[1] + 1e-9):
            raise RuntimeError(f"lunge: {c} leaves its range ({np.degrees(v.min()):.1f}-{np.degrees(v.max()):.1f} deg)")
    return q


def _lunge_profile(t, hold: float, descent: float, bottom: float) -> np.ndarray:
    """0 -> 1 -> 0: ``hold`` s still, descent over ``descent`` s, ``bottom`` s at depth, ascent over
    ``descent`` s, still to the end. Descent and ascent are the 7th-order smooth step
    ``35 x^4 - 84 x^5 + 70 x^6 - 20 x^7`` (velocity, acceleration and jerk zero at both ends), so
    the trial starts and ends at rest and the accelerations have no kinks that a low-pass filter
    of the measured coordinates would round off (a (1 - cos) profile starts with a step in
    acceleration, a minimum-jerk one with a step in jerk)."""
    def smooth(x):
        x = np.clip(x, 0.0, 1.0)
        return x ** 4 * (35.0 - 84.0 * x + 70.0 * x ** 2 - 20.0 * x ** 3)
    t2 = hold + descent
    t3 = t2 + bottom
    return np.where(t < t2, smooth((t - hold) / descent), np.where(t < t3, 1.0, 1.0 - smooth((t - t3) / descent)))


# ---------------------------------------------------------------------------------------------
# trials
# ---------------------------------------------------------------------------------------------

def generate_demo_trials(out_dir, seed: int = 0, mass_kg: float = 75.0, height_m: float = 1.75,
                         rate_hz: float = 100.0) -> dict:
    """Write the static, seated knee-extension and stationary-lunge trials; return their summary."""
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

    # 3. stationary lunge (split squat): right foot forward on force plate 1, left foot behind on
    #    force plate 2 with its heel raised; ground reactions from the whole-body inverse dynamics
    rng = np.random.default_rng([seed, 2])
    L = LUNGE
    t = trial_time(L["duration_s"])
    s = _lunge_profile(t, L["hold_s"], L["descent_s"], L["bottom_s"])
    ramp = lambda key: (L[key][0] + (L[key][1] - L[key][0]) * s) * deg   # noqa: E731
    stand = _q_matrix(model, 1, {})
    P0 = body_transforms(model, stand)
    m0 = marker_positions(model, stand)[0]
    front_T = P0["calcn_r"][0]                                   # the right foot stays as in standing
    heel, toe = m0[names.index("R.Heel")], m0[names.index("R.Toe")]
    mtp_r = (front_T @ model.joints["mtp_r"].parent_offset)[:3, 3]
    mid_r = 0.5 * (heel[2] + toe[2])
    step = L["step_m"] * scale
    mtp_l = (P0["calcn_l"][0] @ model.joints["mtp_l"].parent_offset)[:3, 3]
    pivot = np.array([mtp_l[0] - step, 0.0, mtp_l[2]])           # left metatarsal heads, on the floor
    box = L["cop_box_m"]
    feet = [{"body": "calcn_r", "cop_x": (heel[0] + 0.1 * (toe[0] - heel[0]), mtp_r[0]),   # heel .. MT heads
             "cop_z": (mid_r - box[1], mid_r + box[1])},
            {"body": "calcn_l", "cop_x": (pivot[0] - box[0], pivot[0] + box[0]),
             "cop_z": (pivot[2] - box[1], pivot[2] + box[1])}]
    rear0 = P0["calcn_l"][0].copy()
    rear0[0, 3] -= step
    Rz = axis_rotation(np.array([0.0, 0.0, 1.0]), -ramp("rear_heel_lift_deg"))   # heel up about the pivot
    rear_T = np.tile(np.eye(4), (t.size, 1, 1))
    rear_T[:, :3, :3] = Rz @ rear0[:3, :3]
    rear_T[:, :3, 3] = pivot + np.einsum("nij,j->ni", Rz, rear0[:3, 3] - pivot)
    q = _q_matrix(model, t.size, {"knee_flex_r": L["knee_flex_r_deg"] * deg * s,
                                  "ankle_flex_r": ramp("ankle_flex_r_deg"), "lumbar_ext": ramp("lumbar_ext_deg"),
                                  "hip_flex_r": 30 * deg, "hip_flex_l": 0.0, "knee_flex_l": 40 * deg})
    tilt = ramp("pelvis_tilt_deg")
    # whole-body COM z between the feet in their quasi-static load share (nominal front CoP)
    nominal_front = np.array([heel[0] + L["front_cop_fraction"] * (toe[0] - heel[0]), mid_r])
    share = np.full(t.size, 0.6)
    for _ in range(3):
        q = _solve_lunge(model, q, front_T, rear_T, tilt, share * nominal_front[1] + (1 - share) * pivot[2])
        com_x = _com(model, body_transforms(model, q))[0][:, 0]
        share = (com_x - pivot[0]) / (nominal_front[0] - pivot[0])
    grf_r, grf_l, _ = ground_reaction_from_motion(model, t, q, feet)
    share = grf_r[:, 1] / (grf_r[:, 1] + grf_l[:, 1])
    info, qf = emit("lunge", t, q, rng, L["knee_flex_r_deg"] * deg)
    info["grf"] = str(write_storage(out / "lunge_grf.mot", t, GRF_COLUMNS + [f"1_{c}" for c in GRF_COLUMNS],
                                    np.column_stack([grf_r, grf_l]), name="lunge_grf"))
    info["external_loads"] = str(write_external_loads(
        out / "lunge_external_loads.xml", "lunge_grf.mot",
        forces=[dict(name="right_foot", body="calcn_r", force_prefix="ground_force_v",
                     point_prefix="ground_force_p", torque_prefix="ground_torque_"),
                dict(name="left_foot", body="calcn_l", force_prefix="1_ground_force_v",
                     point_prefix="1_ground_force_p", torque_prefix="1_ground_torque_")]))
    bw = mass_kg * -GRAVITY[1]
    deepest = int(np.argmax(s))
    info["peak_knee_flex_deg"] = float(q[:, cn.index("knee_flex_r")].max() / deg)
    info["peak_hip_flex_deg"] = float(q[:, cn.index("hip_flex_r")].max() / deg)
    info["peak_ankle_flex_deg"] = float(q[:, cn.index("ankle_flex_r")].max() / deg)
    info["peak_knee_flex_l_deg"] = float(q[:, cn.index("knee_flex_l")].max() / deg)
    info["trunk_lean_at_depth_deg"] = float(-(q[deepest, cn.index("pelvis_tilt")]
                                             + q[deepest, cn.index("lumbar_ext")]) / deg)
    info["mean_vertical_grf_over_bw"] = float((grf_r[:, 1] + grf_l[:, 1]).mean() / bw)
    info["peak_vertical_grf_over_bw"] = float((grf_r[:, 1] + grf_l[:, 1]).max() / bw)
    info["front_foot_peak_vertical_grf_over_bw"] = float(grf_r[:, 1].max() / bw)
    info["front_foot_share_range"] = [float(share.min()), float(share.max())]
    info["front_foot_share_at_depth"] = float(share[deepest])
    choices.append(
        f"lunge: stationary lunge (split squat), {L['duration_s']} s: still {L['hold_s']} s, descent "
        f"{L['descent_s']} s, {L['bottom_s']} s at depth, ascent {L['descent_s']} s, still (s(t) 0 -> 1 -> 0, "
        "7th-order smooth steps: zero velocity, acceleration and jerk at every junction). Right (front) foot "
        f"flat at its standing pose; left (rear) foot {L['step_m']} m (x height/1.75 m) behind, heel raised "
        f"{L['rear_heel_lift_deg'][0]} -> {L['rear_heel_lift_deg'][1]} deg about its metatarsal heads (mtp_l "
        f"kept at 0: no toe markers). Right knee 0 -> {L['knee_flex_r_deg']} deg, right ankle "
        f"{L['ankle_flex_r_deg'][0]} -> {L['ankle_flex_r_deg'][1]} deg, pelvis tilt {L['pelvis_tilt_deg'][0]} -> "
        f"{L['pelvis_tilt_deg'][1]} deg, lumbar extension {L['lumbar_ext_deg'][0]} -> {L['lumbar_ext_deg'][1]} deg "
        "(trunk upright: in the generic model the hip extensors, not the knee, limit a forward lean at 90 deg); "
        "pelvis in closed form from the front foot; hip_flex_r (pelvis tilt), hip_add_r, hip_rot_r, subt_angle_r "
        "(pelvis level and facing forward, whole-body COM z between the feet in their quasi-static load share) "
        "and the six left-leg coordinates (rear-foot pose) by a vectorised Newton solve; every coordinate "
        "within its range")
    choices.append(
        "lunge GRF: the whole-body external wrench from the model's inverse dynamics of the true motion "
        "(kneeflow.ms.inverse_dynamics, no loads, no filtering), shared between two plates, right "
        "(ground_force_*, applied to calcn_r) and left (1_ground_force_*, calcn_l), by the share that minimises "
        "the squared leg joint moments over LOAD_SHARING_SCALES_NM plus the squared free moments over "
        "FREE_MOMENT_SCALE_NM, CoPs within the right foot (10 % of heel-toe .. metatarsal heads, "
        f"+-{box[1] * 1e3:.0f} mm of the heel-toe midline) and around the left metatarsal heads "
        f"(+-{box[0] * 1e3:.0f} mm, +-{box[1] * 1e3:.0f} mm), >= 10 % of the vertical force and friction 0.6 per "
        "foot (one OSQP QP); the two loads reproduce the wrench exactly: zero pelvis residuals on the true motion")

    lengths = dict(segment_lengths(model), mass_kg=float(mass_kg), height_m=float(height_m))
    summary["segment_lengths"] = str(_write_json(truth / "segment_lengths.json", lengths))
    summary["out_dir"] = str(out)
    _write_json(truth / "trials.json", summary)
    return summary
