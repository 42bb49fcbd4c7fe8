"""Tibiofemoral contact force from muscle forces and inverse dynamics, with a medial/lateral split.

The classic musculoskeletal estimate (e.g. Winby et al. 2009, J Biomech 42:2294; also
Kutzner/Bergmann-style validations, Lerner et al. 2015): at each frame the load carried by the
articular contact is what the net intersegmental load at the knee leaves after the muscles that
cross the knee have taken their share. Everything is expressed in the tibia frame, about the knee
centre O, as loads acting **on the tibia** (the distal side of the joint):

    F_ID = J + sum_m F_m u_m                        (forces)
    M_ID = M_J + sum_m (p_m - O) x F_m u_m          (moments about O)

* ``F_ID``, ``M_ID``: net intersegmental force and moment exerted on the tibia by the proximal
  side, from inverse dynamics of the shank + foot (for example ``F_ID = m_d a_d - GRF - m_d g``
  summed over the distal segments, rotated into the tibia frame); M_ID may be omitted (then only
  the total force is meaningful and the split is made as if M_ID = 0).
* ``F_m`` (N, tendon force, >= 0) and ``u_m``: unit vector of the force muscle m applies to the
  tibia where its path crosses the joint (from the tibial side point towards the next point of the
  path, as produced by the path module); ``p_m`` a point on that line of action (e.g. the tibial
  via/insertion point); lines through O when no points are given.
* ``J``: the tibiofemoral contact force (femur on tibia); ``compressive = -J . e_long`` (N, positive
  when the femur pushes the tibia distally) with ``e_long`` the tibial long axis (default +y, the
  OpenSim convention).

Medial/lateral split (Winby et al. 2009: two contact points on the plateau, typically 20 mm medial
and lateral of the knee centre): the compressive force is carried by two forces along -e_long at
the medial and lateral contact points C_M, C_L, whose moment about the frontal-plane (anterior-
posterior) axis ``e_ap = e_long x e_ml`` must balance what the muscles leave of M_ID:

    F_M + F_L = compressive
    F_M d_M + F_L d_L + h s_ml = M_fr = e_ap . (M_ID - sum_m (p_m - O) x F_m u_m)

with ``e_ml`` the unit medial->lateral direction (C_L - C_M, made perpendicular to e_long),
``d = (C - O) . e_ml`` the signed lateral offsets of the contact points, ``h`` their mean height
``(C - O) . e_long`` and ``s_ml = J . e_ml`` the mediolateral contact shear (whose moment about
e_ap does not depend on how it is shared between the condyles). Hence

    F_L = (M_fr - h s_ml - compressive d_M) / (d_L - d_M),   F_M = compressive - F_L.

A negative compartment force means the frontal-plane moment cannot be balanced by compression of
both condyles (lift-off); it is reported as computed and flagged in ``liftoff``. The moment
components that the two contact forces cannot balance (sagittal, transverse and what remains of the
frontal one; carried by ligaments and the contact shear distribution in reality) are returned as
``unbalanced_moment``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["TibiofemoralReaction", "tibiofemoral_reaction", "WINBY_CONTACT_OFFSET"]

WINBY_CONTACT_OFFSET = 0.020   # m, medial/lateral contact points either side of the knee centre


@dataclass
class TibiofemoralReaction:
    """Per-frame tibiofemoral loads in the tibia frame (n frames)."""
    contact_force: np.ndarray       # (n, 3) J, femur on tibia, N
    muscle_force: np.ndarray        # (n, 3) resultant of the knee-crossing muscle forces on the tibia
    compressive: np.ndarray         # (n,) -J . e_long, N
    shear: np.ndarray               # (n, 3) part of J perpendicular to e_long
    total: np.ndarray               # (n,) |J|
    medial: np.ndarray              # (n,) medial compartment compressive force, N
    lateral: np.ndarray             # (n,) lateral compartment compressive force, N
    frontal_moment: np.ndarray      # (n,) M_fr about e_ap left for the contact, N m
    unbalanced_moment: np.ndarray   # (n, 3) M_ID - muscle moments - moments of the two contact forces
    liftoff: np.ndarray             # (n,) bool: a compartment force is negative
    long_axis: np.ndarray           # (3,)
    ml_axis: np.ndarray             # (n, 3) medial -> lateral
    ap_axis: np.ndarray             # (n, 3) e_long x e_ml
    intersegmental_force: np.ndarray | None = None     # (n, 3) F_ID, N
    intersegmental_moment: np.ndarray | None = None    # (n, 3) M_ID about the knee centre, N m
    check_adduction_moment: np.ndarray | None = None   # (n,) M_ID on the joint's adduction axis, N m


def _frames(x, name, n, source, width=3):
    a = np.asarray(x, dtype=float)
    if a.shape == (width,):
        a = np.broadcast_to(a, (n, width))
    if a.shape != (n, width) or not np.all(np.isfinite(a)):
        raise InputError(source, name, f"finite values of shape ({width},) or ({n}, {width})", str(a.shape))
    return a


def _unit(v, eps=1e-12):
    nrm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(nrm < eps):
        raise ValueError("zero vector")
    return v / nrm


def tibiofemoral_reaction(muscle_forces, lines_of_action, intersegmental_force,
                          intersegmental_moment=None, *, medial_point=(0.0, 0.0, -WINBY_CONTACT_OFFSET),
                          lateral_point=(0.0, 0.0, WINBY_CONTACT_OFFSET), muscle_points=None,
                          knee_centre=(0.0, 0.0, 0.0), long_axis=(0.0, 1.0, 0.0), crosses_knee=None,
                          source=None) -> TibiofemoralReaction:
    """Tibiofemoral contact force and its medial/lateral split per frame (see the module doc).

    Parameters (tibia frame, SI)
    ----------------------------
    muscle_forces : (n, m) tendon forces, N (NaN rows, e.g. failed static-optimisation frames,
        propagate as NaN)
    lines_of_action : (n, m, 3) unit vectors of the forces on the tibia
    intersegmental_force : (n, 3) net force on the tibia from the proximal side (inverse dynamics)
    intersegmental_moment : (n, 3) net moment on the tibia about the knee centre, or None (zero)
    medial_point, lateral_point : (3,) or (n, 3) contact points; defaults +-20 mm along z
        (right knee, OpenSim axes; pass the points of the subject's plateau frame)
    muscle_points : (n, m, 3) or (m, 3) points on the lines of action, or None (through the centre)
    knee_centre : (3,) or (n, 3); long_axis : (3,) tibial long axis (proximal positive)
    crosses_knee : (m,) bool mask of muscles to include (default all)
    """
    F = np.asarray(muscle_forces, dtype=float)
    if F.ndim != 2:
        raise InputError(source, "muscle_forces", "an array (n_frames, n_muscles)", str(F.shape))
    n, m = F.shape
    U = np.asarray(lines_of_action, dtype=float)
    if U.shape != (n, m, 3) or not np.all(np.isfinite(U)):
        raise InputError(source, "lines_of_action", f"finite unit vectors of shape ({n}, {m}, 3)", str(U.shape))
    norms = np.linalg.norm(U, axis=2)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        raise InputError(source, "lines_of_action", "unit vectors", f"norms in [{norms.min():g}, {norms.max():g}]")
    if np.any(F[np.isfinite(F)] < -1e-9):
        raise InputError(source, "muscle_forces", "tensile (non-negative) forces", f"min {np.nanmin(F):g}")
    F_id = _frames(intersegmental_force, "intersegmental_force", n, source)
    M_id = np.zeros((n, 3)) if intersegmental_moment is None else _frames(
        intersegmental_moment, "intersegmental_moment", n, source)
    O = _frames(knee_centre, "knee_centre", n, source)
    CM = _frames(medial_point, "medial_point", n, source)
    CL = _frames(lateral_point, "lateral_point", n, source)
    e_long = np.asarray(long_axis, dtype=float)
    if e_long.shape != (3,) or not np.all(np.isfinite(e_long)) or np.linalg.norm(e_long) == 0:
        raise InputError(source, "long_axis", "a non-zero vector (3,)", str(e_long.shape))
    e_long = e_long / np.linalg.norm(e_long)
    if crosses_knee is None:
        mask = np.ones(m, dtype=bool)
    else:
        mask = np.asarray(crosses_knee, dtype=bool)
        if mask.shape != (m,):
            raise InputError(source, "crosses_knee", f"a boolean mask of length {m}", str(mask.shape))
    if muscle_points is None:
        Pm = np.broadcast_to(O[:, None, :], (n, m, 3))
    else:
        Pm = np.asarray(muscle_points, dtype=float)
        if Pm.shape == (m, 3):
            Pm = np.broadcast_to(Pm, (n, m, 3))
        if Pm.shape != (n, m, 3) or not np.all(np.isfinite(Pm)):
            raise InputError(source, "muscle_points", f"finite points of shape ({n}, {m}, 3) or ({m}, 3)",
                             str(np.shape(muscle_points)))

    Fk = np.where(mask[None, :], F, 0.0)
    f_vec = Fk[:, :, None] * U                                   # (n, m, 3)
    muscle_force = f_vec.sum(axis=1)
    muscle_moment = np.cross(Pm - O[:, None, :], f_vec).sum(axis=1)
    J = F_id - muscle_force
    compressive = -(J @ e_long)
    shear = J + compressive[:, None] * e_long[None, :]

    ml = CL - CM
    ml = ml - (ml @ e_long)[:, None] * e_long[None, :]
    try:
        e_ml = _unit(ml)
    except ValueError:
        raise InputError(source, "medial_point/lateral_point",
                         "distinct contact points separated across the long axis", "coincident points") from None
    e_ap = np.cross(e_long[None, :], e_ml)
    d_M = np.einsum("ij,ij->i", CM - O, e_ml)
    d_L = np.einsum("ij,ij->i", CL - O, e_ml)
    h = 0.5 * ((CM - O) @ e_long + (CL - O) @ e_long)
    s_ml = np.einsum("ij,ij->i", J, e_ml)
    M_left = M_id - muscle_moment
    M_fr = np.einsum("ij,ij->i", M_left, e_ap)
    lateral = (M_fr - h * s_ml - compressive * d_M) / (d_L - d_M)
    medial = compressive - lateral
    # moments of the two compartment forces (along -e_long) and of the shear (at mean height)
    JM = -medial[:, None] * e_long[None, :]
    JL = -lateral[:, None] * e_long[None, :]
    C_mid = 0.5 * (CM + CL)
    contact_moment = np.cross(CM - O, JM) + np.cross(CL - O, JL) + np.cross(C_mid - O, shear)
    unbalanced = M_left - contact_moment
    with np.errstate(invalid="ignore"):
        liftoff = (medial < 0) | (lateral < 0)
    return TibiofemoralReaction(contact_force=J, muscle_force=muscle_force, compressive=compressive,
                                shear=shear, total=np.linalg.norm(J, axis=1), medial=medial,
                                lateral=lateral, frontal_moment=M_fr, unbalanced_moment=unbalanced,
                                liftoff=liftoff, long_axis=e_long, ml_axis=e_ml, ap_axis=e_ap,
                                intersegmental_force=F_id, intersegmental_moment=M_id)


def knee_reaction_from_model(model, time_s, q, muscle_forces, muscle_names, loads=None, *,
                             knee_joint: str = "knee_r", flexion: str = "knee_flex_r",
                             adduction: str = "knee_add_r", adduction_moment=None,
                             tendon_to_quadriceps=None, gravity=(0.0, -9.80665, 0.0), source=None
                             ) -> TibiofemoralReaction:
    """Tibiofemoral reaction of a right knee from a model, its motion and its muscle forces.

    - Net intersegmental load on the tibia, both from the Newton-Euler equations of the tibia and
      every body distal to it (centre-of-mass and angular-momentum trajectories differentiated
      numerically), minus the external loads on them, about the knee centre (the origin of the
      joint's frame on the tibia) and expressed in the tibia frame:
      ``F_ID = sum m (a_com - g) - sum F_ext`` and
      ``M_ID = sum [(c - O) x m (a_com - g) + dH_c/dt] - sum [(P - O) x F_ext + T_ext]``.
      The whole moment vector is needed: the split uses its component about the tibia's anterior
      axis, and the muscle moments it is balanced against are full 3-D moments in the tibia frame.
      The inverse-dynamics generalized force of ``adduction`` alone is the moment about the joint's
      adduction axis, which turns with the coupled knee rotation (about 15 deg at 90 deg of flexion
      in the generic model): it leaves out the share of the large flexion moment that lies along the
      tibial anterior axis (15-25 N m at 75-90 deg in the demo lunge, i.e. 0.4-0.6 kN taken
      from one compartment and put on the other).
      ``adduction_moment`` (that generalized force, optional) is therefore only a check:
      ``check_adduction_moment`` of the result is the projection of M_ID on the joint's adduction
      axis, which should match it.
    - Muscles crossing the knee (spanning ``flexion``) pull on the tibia along the segment from
      their last point on a distal body to the adjacent proximal point (straight segment,
      wrapping not applied to the direction). Muscles inserting on the patella act through the
      patellar tendon (ligaments between patella and tibia, resultant line): tendon force =
      ``tendon_to_quadriceps(flexion)`` x their force (from the patellofemoral coupling's
      three-force equilibrium); when not given, the ratio that gives the tendon the knee moment
      the muscle has in the model (:func:`_tendon_to_quadriceps_from_moments`; a ratio of 1 would
      ignore that the patella's path sets the quadriceps' moment arm).
    - Medial/lateral split at +-20 mm along the tibia's mediolateral axis (Winby et al. 2009).
    """
    from .kinematics import body_transforms, path_point_positions
    from .paths import spanning_mask

    q = np.asarray(q, dtype=float)
    time_s = np.asarray(time_s, dtype=float)
    n = len(time_s)
    joint = model.joints[knee_joint]
    tibia = joint.child_body
    children: dict[str, list[str]] = {}
    for j in model.joints.values():
        if not j.reversed:
            children.setdefault(j.parent_body, []).append(j.child_body)
    distal, stack = set(), [tibia]
    while stack:
        body = stack.pop()
        if body not in distal:
            distal.add(body)
            stack.extend(children.get(body, []))
    poses = body_transforms(model, q)
    g = np.asarray(gravity, dtype=float)
    R_tibia = poses[tibia][:, :3, :3]
    to_tibia = lambda v: np.einsum("nji,nj->ni", R_tibia, v)  # noqa: E731 (R^T v per frame)
    knee_centre_ground = np.einsum("nij,j->ni", R_tibia, joint.child_offset[:3, 3]) + poses[tibia][:, :3, 3]
    d_dt = lambda x: np.gradient(x, time_s, axis=0)  # noqa: E731
    force_ground = np.zeros((n, 3))
    moment_ground = np.zeros((n, 3))           # about the knee centre
    for body in distal:
        b = model.bodies[body]
        if b.mass <= 0:
            continue
        R = poses[body][:, :3, :3]
        com = np.einsum("nij,j->ni", R, np.asarray(b.mass_center, float)) + poses[body][:, :3, 3]
        f = b.mass * (d_dt(d_dt(com)) - g)
        force_ground += f
        W = np.einsum("nij,nkj->nik", d_dt(R), R)              # dR/dt R^T = [omega]x
        omega = 0.5 * np.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], axis=1)
        H = np.einsum("nij,jk,nlk,nl->ni", R, np.asarray(b.inertia, float), R, omega)
        moment_ground += np.cross(com - knee_centre_ground, f) + d_dt(H)
    for load in loads or []:
        if load.body in distal:
            values = np.column_stack([np.asarray(load.force, float), np.asarray(load.point, float),
                                      np.asarray(load.torque, float)])
            if load.time_s is not None:
                values = np.stack([np.interp(time_s, load.time_s, values[:, k]) for k in range(9)], axis=1)
            force_ground -= values[:, :3]
            moment_ground -= np.cross(values[:, 3:6] - knee_centre_ground, values[:, :3]) + values[:, 6:9]

    names = list(muscle_names)
    crosses = spanning_mask(model, [model.muscles[m].path for m in names], [flexion])[:, 0]
    tendon = [lig for lig in model.ligaments.values()
              if {p.body for p in lig.path.points} >= {"patella_r", tibia}
              and {p.body for p in lig.path.points} <= {"patella_r", tibia}]
    units = np.zeros((n, len(names), 3))
    points = np.zeros((n, len(names), 3))
    forces = np.nan_to_num(np.asarray(muscle_forces, dtype=float))
    flex = q[:, model.coordinate_names.index(flexion)]
    ratio = None if tendon_to_quadriceps is None else np.asarray(tendon_to_quadriceps(flex), float)
    tendon_line = None
    if tendon:
        tibial, patellar = _tendon_points(model, tendon, q, tibia)
        tendon_line = (tibial, patellar - tibial)
        if ratio is None:
            on_patella = [m for k, m in enumerate(names) if crosses[k]
                          and "patella_r" in {pt.body for pt in model.muscles[m].path.points}]
            ratios = _tendon_to_quadriceps_from_moments(model, q, flexion, tendon, tibia, joint.parent_body,
                                                        on_patella)
    for k, name in enumerate(names):
        if not crosses[k]:
            continue
        path = model.muscles[name].path
        pts, active = path_point_positions(model, path, q)
        bodies = [p.body for p in path.points]
        if "patella_r" in bodies and tendon_line is not None:
            start, direction = tendon_line
            forces[:, k] *= ratio if ratio is not None else ratios[name]
        else:
            distal_idx = [i for i, b in enumerate(bodies) if b in distal]
            if not distal_idx:
                crosses[k] = False
                continue
            first, last = distal_idx[0], distal_idx[-1]
            neighbour = first - 1 if first > 0 and bodies[first - 1] not in distal else last + 1
            if neighbour >= len(bodies):
                crosses[k] = False
                continue
            anchor = first if neighbour == first - 1 else last
            start, direction = pts[:, anchor], pts[:, neighbour] - pts[:, anchor]
        units[:, k] = to_tibia(direction / np.linalg.norm(direction, axis=1, keepdims=True))
        points[:, k] = to_tibia(start - knee_centre_ground)
    units[:, ~crosses] = np.array([0.0, 1.0, 0.0])
    reaction = tibiofemoral_reaction(forces, units, to_tibia(force_ground), to_tibia(moment_ground),
                                     muscle_points=points, crosses_knee=crosses, source=source)
    if adduction_moment is not None:
        reaction.check_adduction_moment = np.einsum("ni,ni->n", moment_ground,
                                                    _joint_axis_in_ground(model, joint, q, poses, adduction))
    return reaction


def _tendon_points(model, tendon, q, tibia):
    """Mean tibial and patellar attachment points (n, 3), ground, of the patellar-tendon strands."""
    from .kinematics import path_point_positions

    tib_pts, pat_pts = [], []
    for lig in tendon:
        pts, _ = path_point_positions(model, lig.path, q)
        bodies = [p.body for p in lig.path.points]
        tib_pts.append(pts[:, bodies.index(tibia)])
        pat_pts.append(pts[:, bodies.index("patella_r")])
    return np.mean(tib_pts, axis=0), np.mean(pat_pts, axis=0)


def _tendon_to_quadriceps_from_moments(model, q, flexion, tendon, tibia, femur, muscles,
                                       step: float = 1e-4, limit: float = 2.0) -> dict:
    """Patellar-tendon force per unit force of each quadriceps muscle: {muscle: (n,)}.

    Without a patellofemoral force balance (no coupling diagnostics), the ratio is the one that
    gives the tendon's pull on the tibia the generalized force on knee flexion that the muscle has
    in the model (the moment static optimisation assigned it): ``F_t (u . dp/dq) = F_m r_m``, with
    ``r_m = -dL_m/dq`` the muscle's moment arm about ``flexion`` along the model's (coupled)
    patellar path, ``p`` the tendon's tibial attachment in the femur frame, ``u`` the unit direction
    of the tendon force on the tibia (towards the patella), both derivatives by central differences
    of ``step`` rad. Taking the tendon force equal to the quadriceps force instead (a ratio of 1)
    breaks the knee's moment balance wherever the patella's path gives the quadriceps a smaller
    moment arm than the tendon's: at 90 deg of flexion in the generic model 2 cm against 5 cm, so
    the tendon force came out 2-2.5 times too large (the demo lunge's contact peak 7.4 instead of
    3.7 body weights). Clipped to ``[0, limit]``.
    """
    from .kinematics import body_transforms, rigid_inverse
    from .paths import muscle_tendon_lengths

    j = model.coordinate_names.index(flexion)
    qp, qm = q.copy(), q.copy()
    qp[:, j] += step
    qm[:, j] -= step
    arms = -(muscle_tendon_lengths(model, qp, muscles) - muscle_tendon_lengths(model, qm, muscles)) / (2 * step)

    def in_femur(qq):
        tib, pat = _tendon_points(model, tendon, qq, tibia)
        inv = rigid_inverse(body_transforms(model, qq)[femur])
        return tuple(np.einsum("nij,nj->ni", inv[:, :3, :3], x) + inv[:, :3, 3] for x in (tib, pat))

    tib, pat = in_femur(q)
    u = (pat - tib) / np.linalg.norm(pat - tib, axis=1, keepdims=True)
    dp = (in_femur(qp)[0] - in_femur(qm)[0]) / (2 * step)
    arm_tendon = np.einsum("ni,ni->n", u, dp)
    with np.errstate(divide="ignore", invalid="ignore"):
        return {m: np.clip(np.nan_to_num(arms[:, k] / arm_tendon, nan=1.0), 0.0, limit)
                for k, m in enumerate(muscles)}


def _joint_axis_in_ground(model, joint, q, poses, coordinate):
    """(n, 3) ground direction of the rotation axis of ``joint`` driven by ``coordinate``."""
    from .kinematics import axis_rotation, coordinate_values

    values, _ = coordinate_values(model, q)
    n = len(next(iter(values.values())))
    R = np.einsum("nij,jk->nik", poses[joint.parent_body][:, :3, :3], joint.parent_offset[:3, :3])
    for axis in joint.axes[:3]:
        arg = values[axis.coordinates[0]] if axis.coordinates else np.zeros(n)
        if axis.coordinates and axis.coordinates[0] == coordinate:
            return np.einsum("nij,j->ni", R, axis.axis)
        R = R @ axis_rotation(axis.axis, np.broadcast_to(axis.function.evaluate(arg), (n,)))
    raise KeyError(f"{coordinate} drives no rotation of joint {joint.name}")
