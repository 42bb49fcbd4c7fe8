"""Tibiofemoral reaction from a model (kneeflow.ms.joint_reactions.knee_reaction_from_model): the
intersegmental moment, the sign of the medial/lateral split of a right knee, and the patellar
tendon force the quadriceps imply."""

import numpy as np
import pytest

from kneeflow.ms.generic_model import load_generic_model
from kneeflow.ms.inverse_dynamics import AppliedLoad, inverse_dynamics
from kneeflow.ms.joint_reactions import (_joint_axis_in_ground, _tendon_to_quadriceps_from_moments,
                                         knee_reaction_from_model)
from kneeflow.ms.kinematics import body_transforms, coordinate_values
from kneeflow.ms.paths import moment_arms

QUADS = ["vasmed_r", "vaslat_r", "vasint_r", "recfem_r"]


@pytest.fixture(scope="module")
def model():
    return load_generic_model()


def _pose(model, n, **deg):
    """(n, c) every coordinate (dependent ones computed) from defaults and ``deg`` overrides."""
    values, _ = coordinate_values(model, {k: np.full(n, np.radians(v)) for k, v in deg.items()} or None)
    return np.column_stack([np.broadcast_to(values[c], (n,)) for c in model.coordinate_names])


def _foot_load(model, q, cop_offset_z, force=(0.0, 700.0, 0.0)):
    """A constant ground force on calcn_r at the floor point below the right ankle, shifted along z."""
    n = len(q)
    ankle = body_transforms(model, q)["talus_r"][:, :3, 3]
    point = ankle * [1.0, 0.0, 1.0] + [0.0, 0.0, cop_offset_z]
    return AppliedLoad(body="calcn_r", force=np.tile(force, (n, 1)), point=point, torque=np.zeros((n, 3)),
                       name="right_foot")


def test_intersegmental_moment_is_the_inverse_dynamics_one(model):
    """M_ID (Newton-Euler of the shank and foot) projected on the knee's adduction and flexion axes
    gives the inverse-dynamics generalized forces of knee_add_r and knee_flex_r (slope -1)."""
    t = np.arange(41) * 0.01
    knee = 45 + 30 * np.sin(2 * np.pi * t)                  # a moving knee, with its coupled rotation
    values, _ = coordinate_values(model, {"knee_flex_r": np.radians(knee), "hip_flex_r": np.full(41, 0.5)})
    q = np.column_stack([values[c] for c in model.coordinate_names])
    load = _foot_load(model, q, -0.03)
    dyn = inverse_dynamics(model, t, q, [load], cutoff_hz=None)
    forces = np.zeros((41, len(model.muscles)))
    res = knee_reaction_from_model(model, t, dyn.q, forces, list(model.muscles), [load],
                                   adduction_moment=dyn.column("knee_add_r"))
    inner = slice(2, -2)                                    # numerical derivatives at the ends
    assert np.allclose(res.check_adduction_moment[inner], dyn.column("knee_add_r")[inner], atol=0.05)
    poses = body_transforms(model, dyn.q)
    joint = model.joints["knee_r"]
    flex_axis = _joint_axis_in_ground(model, joint, dyn.q, poses, "knee_flex_r")
    R = poses["tibia_r"][:, :3, :3]
    m_id_ground = np.einsum("nij,nj->ni", R, res.intersegmental_moment)     # tibia frame -> ground
    assert np.allclose(np.einsum("ni,ni->n", m_id_ground, flex_axis)[inner],
                       -dyn.column("knee_flex_r")[inner], atol=0.05)      # the flexion axis has slope -1
    # the adduction generalized force alone is not the tibial frontal moment: with the coupled knee
    # rotation the flexion moment has a component along the tibia's anterior axis
    assert np.abs(res.intersegmental_moment[inner, 0] - dyn.column("knee_add_r")[inner]).max() > 5.0


def test_right_knee_external_adduction_loads_the_medial_compartment(model):
    """A ground force medial to the right knee (an external adduction/varus moment) loads the medial
    condyle; moved lateral of the knee it loads the lateral one (x anterior, z lateral)."""
    t = np.arange(11) * 0.01
    q = _pose(model, 11)
    knee_z = body_transforms(model, q)["tibia_r"][0, 2, 3]
    ankle_z = body_transforms(model, q)["talus_r"][0, 2, 3]
    forces = np.zeros((11, len(model.muscles)))
    medial = knee_reaction_from_model(model, t, q, forces, list(model.muscles),
                                      [_foot_load(model, q, (knee_z - 0.04) - ankle_z)])
    lateral = knee_reaction_from_model(model, t, q, forces, list(model.muscles),
                                       [_foot_load(model, q, (knee_z + 0.04) - ankle_z)])
    assert (medial.frontal_moment < 0).all() and (lateral.frontal_moment > 0).all()
    assert (medial.medial > medial.lateral).all() and (lateral.lateral > lateral.medial).all()
    assert medial.compressive == pytest.approx(lateral.compressive, rel=1e-6)


def test_quadriceps_tendon_ratio_balances_the_knee_moment(model):
    """The patellar-tendon force per unit quadriceps force is the one whose generalized force on the
    (coupled) knee flexion equals the quadriceps' own, r_m F_m: checked against inverse dynamics of
    the tendon force applied to the tibia (knee coordinates combined along their couplers)."""
    flex_deg = np.array([10.0, 30.0, 45.0, 60.0, 75.0, 90.0])
    values, _ = coordinate_values(model, {"knee_flex_r": np.radians(flex_deg), "hip_flex_r": np.full(6, 1.0)})
    q = np.column_stack([values[c] for c in model.coordinate_names])
    tendon = [lig for name, lig in model.ligaments.items() if name.startswith("PT") and name.endswith("_r")]
    ratios = _tendon_to_quadriceps_from_moments(model, q, "knee_flex_r", tendon, "tibia_r", "femur_r", QUADS)
    arms, _ = moment_arms(model, q, muscle_names=QUADS, coordinate_names=["knee_flex_r"])
    # generalized forces of a unit tendon force on the tibia (inverse dynamics with and without it)
    tib = np.mean([lig.path.points[1].location for lig in tendon], axis=0)
    pat = np.mean([lig.path.points[0].location for lig in tendon], axis=0)
    poses = body_transforms(model, q)
    p_tib = np.einsum("nij,j->ni", poses["tibia_r"][:, :3, :3], tib) + poses["tibia_r"][:, :3, 3]
    p_pat = np.einsum("nij,j->ni", poses["patella_r"][:, :3, :3], pat) + poses["patella_r"][:, :3, 3]
    u = (p_pat - p_tib) / np.linalg.norm(p_pat - p_tib, axis=1, keepdims=True)
    t = np.arange(6) * 0.01
    base = inverse_dynamics(model, t, q, None, cutoff_hz=None)
    loaded = inverse_dynamics(model, t, q, [AppliedLoad("tibia_r", u, p_tib, np.zeros((6, 3)))], cutoff_hz=None)
    gen = base.generalized_forces - loaded.generalized_forces       # J^T u: ID is linear in the loads
    flex = np.radians(flex_deg)
    total = gen[:, model.coordinate_names.index("knee_flex_r")].copy()
    for c in model.constraints:
        if c.independent == ["knee_flex_r"] and c.dependent.startswith("knee_"):
            total += gen[:, model.coordinate_names.index(c.dependent)] * c.scale_factor * c.function.evaluate(flex, 1)
    for k, name in enumerate(QUADS):
        assert np.allclose(ratios[name] * total, arms[:, k, 0], rtol=1e-3, atol=1e-5), name
    # near extension the tendon carries about the quadriceps force, in deep flexion much less
    assert ratios["vaslat_r"][0] == pytest.approx(1.0, abs=0.1)
    assert 0.2 < ratios["vaslat_r"][-1] < 0.7
