"""Equilibrium of a known load: the solved knee balances an applied tibial force to 1e-6.

DM's knee with its straight (non-wrapping) strands only and no contact: at the solution the
strand tensions, computed here directly from the attachment points (not through the solver's
moment arms), must cancel the applied force on the tibia (all three tibial translations are free)
and leave the patella (all six DOF free) in force and moment balance.
"""

import numpy as np
import pytest

pytestmark = pytest.mark.realdata


def _straight_subset(knee):
    from kneeflow.knee.ligaments import StrandSet
    from kneeflow.ms.paths import PathSet

    keep = [i for i, n in enumerate(knee.strands.names)
            if not knee.osim.ligaments[n].path.wraps and len(knee.osim.ligaments[n].path.points) == 2]
    names = [knee.strands.names[i] for i in keep]
    knee.strands = StrandSet(names, [knee.strands.bundle[i] for i in keep], knee.strands.stiffness_n[keep],
                             knee.strands.slack_length_m[keep], knee.strands.transition_strain[keep])
    knee.ligament_paths = PathSet(knee.osim, [knee.osim.ligaments[n].path for n in names], names)
    knee.muscles = []
    knee.muscle_paths = PathSet(knee.osim, [], [])
    knee.muscle_model = None
    return knee.finalize()


def _point(state, knee, pp):
    T = state.poses[pp.body]
    local = pp.frame_in_body[:3, :3] @ pp.location + pp.frame_in_body[:3, 3]
    return T[:3, :3] @ local + T[:3, 3]


def test_applied_tibial_force_is_balanced_by_the_strands(dm_dir):
    from kneeflow.knee.equilibrium import EquilibriumSettings, KneeLoads, solve_equilibrium
    from kneeflow.knee.model import knee_from_osim

    knee = _straight_subset(knee_from_osim(dm_dir / "DM.osim", contact="none"))
    applied = np.array([60.0, -40.0, 25.0])     # N, femoral GS frame, at the tibial GS origin
    loads = KneeLoads(tibia_force_n=applied, gravity=False)
    settings = EquilibriumSettings(force_tol_n=1e-6, moment_tol_nm=1e-8, max_iterations=200,
                                   path_derivative="central", step=1e-6)
    state = solve_equilibrium(knee, np.deg2rad(30.0), None, loads, settings)
    femur = state.poses[knee.femur] @ knee.femur_frame
    on_tibia = np.zeros(3)
    on_patella_f, on_patella_m = np.zeros(3), np.zeros(3)
    patella_origin = state.poses[knee.patella][:3, 3]
    for name, tension in zip(knee.strands.names, state.strand_force_n):
        a, b = knee.osim.ligaments[name].path.points
        pa, pb = _point(state, knee, a), _point(state, knee, b)
        u = (pb - pa) / np.linalg.norm(pb - pa)         # force on a's body points towards b
        for pp, p, direction in ((a, pa, u), (b, pb, -u)):
            if pp.body == knee.tibia:
                on_tibia += tension * direction
            elif pp.body == knee.patella:
                on_patella_f += tension * direction
                on_patella_m += np.cross(p - patella_origin, tension * direction)
    applied_ground = femur[:3, :3] @ applied
    scale = np.linalg.norm(applied)
    assert np.linalg.norm(on_tibia + applied_ground) / scale < 1e-6
    assert np.linalg.norm(on_patella_f) / scale < 1e-6
    assert np.linalg.norm(on_patella_m) / (scale * 0.03) < 1e-6
