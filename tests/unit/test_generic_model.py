"""The project's generic lower-limb model: loading, anthropometry, posture, muscles, .osim round trip."""
import math
import re

import numpy as np
import pytest
import yaml

from kneeflow.errors import InputError
from kneeflow.ms.generic_model import (DEFAULT_YAML, de_leva_inertial_parameters, generic_model_sources,
                                       generic_model_summary, load_generic_model, load_generic_spec,
                                       write_osim)
from kneeflow.ms.kinematics import (body_transforms, coordinate_values, default_coordinates,
                                    marker_positions, path_point_positions)
from kneeflow.ms.osim import parse_osim

REQUIRED_MUSCLES = ["vasmed", "vaslat", "vasint", "recfem", "bflh", "bfsh", "semimem", "semiten", "gasmed",
                    "gaslat", "soleus", "tibant", "glmax1", "glmax2", "glmax3", "glmed1", "glmed2", "glmed3",
                    "iliacus", "psoas", "addmagProx", "addmagMid", "addmagDist", "addmagIsch", "sart", "grac",
                    "tfl"]
KNEE = ["knee_flex", "knee_add", "knee_rot", "knee_tx", "knee_ty", "knee_tz"]
PF = ["pf_flex", "pf_rot", "pf_tilt", "pf_tx", "pf_ty", "pf_tz"]


@pytest.fixture(scope="module")
def model():
    return load_generic_model()


def _length(model, path, q=None):
    pts, active = path_point_positions(model, path, q)
    pts = pts[active]
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))


def _pos(poses, body):
    return poses[body][:3, 3]


def test_packaged_yaml_and_counts(model):
    assert DEFAULT_YAML.is_file()
    s = model.summary()
    assert s["bodies"] == 14 and s["joints"] == 14 and s["coordinates"] == 45
    assert s["muscles"] == 68 and s["ligaments"] == 36 and s["markers"] == 37
    assert s["coordinate_couplers"] == 14 and s["wrap_objects"] == 2
    assert s["joints_by_type"] == {"CustomJoint": 14}
    for side in "rl":
        for name in REQUIRED_MUSCLES:
            assert f"{name}_{side}" in model.muscles
        for c in KNEE + PF:
            assert f"{c}_{side}" in model.coordinates
        bundles = {re.sub(r"\d+_[rl]$", "", n) for n in model.ligaments if n.endswith(side)}
        assert bundles == {"ACLam", "ACLpl", "PCLal", "PCLpm", "MCLs", "MCLd", "LCL", "PT"}
        # quadriceps insert on the patella; the patellar tendon runs from the patella to the tibia
        for q in ("vasmed", "vaslat", "vasint", "recfem"):
            assert model.muscles[f"{q}_{side}"].path.points[-1].body == f"patella_{side}"
        pt = model.ligaments[f"PT2_{side}"].path.points
        assert (pt[0].body, pt[-1].body) == (f"patella_{side}", f"tibia_{side}")
    assert model.joints["knee_r"].coordinates == [f"{c}_r" for c in KNEE]
    assert model.joints["pf_r"].coordinates == [f"{c}_r" for c in PF]
    assert all(c.motion_type in ("rotational", "translational") for c in model.coordinates.values())


def test_every_muscle_and_ligament_cites_a_listed_source():
    spec = load_generic_spec()
    refs = generic_model_sources()
    assert {"deleva1996", "rajagopal2016", "delp1990", "blankevoort1991", "lenhart2015"} <= set(refs)
    for section in ("muscles", "ligaments", "bodies"):
        for name, item in spec[section].items():
            src = str(item.get("source", ""))
            assert any(key in src for key in refs), f"{section}/{name} has no listed source"


def test_total_mass_and_inertias(model):
    assert sum(b.mass for b in model.bodies.values()) == pytest.approx(75.0, abs=1e-3)
    for b in model.bodies.values():
        assert b.mass > 0
        I = b.inertia
        assert np.allclose(I, I.T)
        w = np.linalg.eigvalsh(I)
        assert w.min() > 0
        # triangle inequality of a physical inertia tensor
        assert w[0] + w[1] >= w[2] * (1 - 1e-9)
    assert model.bodies["femur_r"].mass == pytest.approx(0.1416 * 75 - 0.0862, rel=1e-3)
    assert model.bodies["tibia_r"].mass == pytest.approx(0.0433 * 75, rel=1e-3)


def test_inertial_values_reproduce_de_leva():
    spec = load_generic_spec()
    derived = de_leva_inertial_parameters(spec)
    for body, d in derived.items():
        b = spec["bodies"][body]
        assert b["mass"] == pytest.approx(d["mass"], rel=1e-3, abs=1e-4), body
        assert np.allclose(b["mass_center"], d["mass_center"], atol=2e-5), body
        assert np.allclose(b["inertia"], d["inertia"], rtol=1e-4, atol=1e-9), body


def test_segment_lengths_plausible(model):
    lengths = generic_model_summary(model)["segment_lengths"]
    for side in "rl":
        assert lengths[f"thigh_{side}_m"] == pytest.approx(0.4244, abs=0.002)   # de Leva 0.4222 m x 1.75/1.741
        assert lengths[f"shank_{side}_m"] == pytest.approx(0.4362, abs=0.002)   # de Leva 0.4340 m x 1.75/1.741
        assert 0.40 < lengths[f"thigh_{side}_m"] < 0.45 and 0.40 < lengths[f"shank_{side}_m"] < 0.46
    P = body_transforms(model)
    hip_width = np.linalg.norm(_pos(P, "femur_r") - _pos(P, "femur_l"))
    assert 0.14 < hip_width < 0.18
    asis = model.markers["R.Asis"].location_in_body - model.markers["L.Asis"].location_in_body
    assert 0.22 < np.linalg.norm(asis) < 0.30


def test_default_pose_is_standing(model):
    P = body_transforms(model)
    markers = dict(zip(model.markers, marker_positions(model)))
    for side in "rl":
        hip, knee, ankle = _pos(P, f"femur_{side}"), _pos(P, f"tibia_{side}"), _pos(P, f"talus_{side}")
        heel = markers[f"{'R' if side == 'r' else 'L'}.Heel"]
        assert hip[1] > knee[1] > ankle[1] > heel[1] - 0.05
        assert ankle[1] < _pos(P, "pelvis")[1] - 0.8
        # the knee centre lies between hip and ankle, close to the line joining them
        t = np.dot(knee - hip, ankle - hip) / np.dot(ankle - hip, ankle - hip)
        assert 0.45 < t < 0.55
        assert np.linalg.norm(hip + t * (ankle - hip) - knee) < 0.02
        # feet on the ground, patella in front of the knee
        assert _pos(P, f"calcn_{side}")[1] == pytest.approx(0.0, abs=1e-9)
        assert _pos(P, f"patella_{side}")[0] > knee[0] + 0.03
    assert default_coordinates(model)["pelvis_ty"] == pytest.approx(0.984, abs=0.01)
    assert _pos(P, "torso")[1] > _pos(P, "pelvis")[1]
    # the legs are mirror images
    assert np.allclose(_pos(P, "talus_l") * [1, 1, -1], _pos(P, "talus_r"), atol=1e-12)


def test_left_side_mirrors_right_at_mirrored_poses(model):
    rng = np.random.default_rng(3)
    q = {}
    for name, c in model.coordinates.items():
        if name.endswith("_r") and not c.locked:
            q[name] = rng.uniform(*np.clip(c.range, -1.0, 1.0))
            q[name[:-2] + "_l"] = q[name]
    q["knee_flex_r"] = q["knee_flex_l"] = 0.9
    P = body_transforms(model, q)
    M = np.diag([1.0, 1.0, -1.0, 1.0])
    for b in ("femur", "patella", "tibia", "calcn", "toes"):
        assert np.allclose(M @ P[f"{b}_r"] @ M, P[f"{b}_l"], atol=1e-12), b
    assert math.isclose(_length(model, model.muscles["vasmed_r"].path, q),
                        _length(model, model.muscles["vasmed_l"].path, q), rel_tol=1e-12)


def test_knee_flexion_and_coupled_secondary_kinematics(model):
    q90 = {"knee_flex_r": math.radians(90)}
    values, _ = coordinate_values(model, q90)
    assert values["knee_rot_r"][0] == pytest.approx(0.26, abs=0.02)         # Walker 1988 internal rotation
    assert values["pf_flex_r"][0] == pytest.approx(1.27, abs=0.03)          # patella follows the knee
    P0, P90 = body_transforms(model), body_transforms(model, q90)
    shank0 = _pos(P0, "talus_r") - _pos(P0, "tibia_r")
    shank90 = _pos(P90, "talus_r") - _pos(P90, "tibia_r")
    assert shank90[0] < -0.35 and abs(shank90[1]) < 0.15 and shank0[1] < -0.4     # flexion swings the foot back
    # patella moves distally and posteriorly along the femur as the knee flexes
    inv = np.linalg.inv
    p0, p90 = (inv(P0["femur_r"]) @ P0["patella_r"])[:3, 3], (inv(P90["femur_r"]) @ P90["patella_r"])[:3, 3]
    assert p90[0] < p0[0] - 0.04 and p90[1] < p0[1] - 0.01
    # quadriceps lengthen with knee flexion, hamstrings shorten
    for name, sign in (("vasmed_r", 1), ("recfem_r", 1), ("semiten_r", -1), ("bfsh_r", -1)):
        d = _length(model, model.muscles[name].path, q90) - _length(model, model.muscles[name].path)
        assert sign * d > 0.02, name
    for name in ("knee_tz_r", "pf_rot_r", "pf_tilt_r", "pf_tz_r"):
        assert model.coordinates[name].locked
    free = load_generic_model(secondary="free")
    assert not any(c.enforced for c in free.constraints)
    assert not any(c.locked for c in free.coordinates.values())
    assert default_coordinates(free) == pytest.approx(default_coordinates(model))


# The straight line through Rajagopal's path points is 21-22 % shorter than l_opt + l_slack for these
# two adductor magnus bundles already in the source model (their fibres sit on the ascending limb in
# standing); every other muscle is within 20 %.
_SOURCE_SHORT = {"addmagProx": 0.23, "addmagMid": 0.24}


def test_muscle_tendon_lengths_match_fibre_plus_tendon(model):
    for name, mu in model.muscles.items():
        L = _length(model, mu.path)
        ref = mu.optimal_fiber_length + mu.tendon_slack_length
        tol = _SOURCE_SHORT.get(name[:-2], 0.20)
        assert abs(L / ref - 1) < tol, f"{name}: {L:.3f} m vs {ref:.3f} m"
        assert mu.max_isometric_force > 0 and 0 <= mu.pennation_angle_at_optimal < math.radians(30)


def test_moment_arm_signs(model):
    """r = -dL/dq (straight lines, couplers applied): each muscle acts in its anatomical sense."""
    def arm(muscle, coord, q0=None):
        q0 = dict(q0 or {})
        h = 1e-5
        lp = _length(model, model.muscles[muscle].path, {**q0, coord: q0.get(coord, 0.0) + h})
        lm = _length(model, model.muscles[muscle].path, {**q0, coord: q0.get(coord, 0.0) - h})
        return -(lp - lm) / (2 * h)

    bent = {"knee_flex_r": math.radians(30)}
    for m in ("vasmed_r", "vaslat_r", "vasint_r", "recfem_r"):
        assert -0.07 < arm(m, "knee_flex_r", bent) < -0.02, m              # knee extensors
    for m in ("bflh_r", "bfsh_r", "semimem_r", "semiten_r", "gasmed_r", "grac_r", "sart_r"):
        assert arm(m, "knee_flex_r", bent) > 0.005, m                       # knee flexors
    for m in ("gasmed_r", "gaslat_r", "soleus_r"):
        assert -0.07 < arm(m, "ankle_flex_r") < -0.02, m                    # plantarflexors
    assert arm("tibant_r", "ankle_flex_r") > 0.02                           # dorsiflexor
    for m in ("glmax1_r", "glmax2_r", "glmax3_r", "bflh_r", "semimem_r", "addmagIsch_r"):
        assert arm(m, "hip_flex_r") < -0.01, m                              # hip extensors
    for m in ("iliacus_r", "psoas_r", "recfem_r", "tfl_r"):
        assert arm(m, "hip_flex_r") > 0.01, m                               # hip flexors
    for m in ("glmed1_r", "glmed2_r", "glmed3_r", "tfl_r"):
        assert arm(m, "hip_add_r") < -0.02, m                               # hip abductors
    for m in ("addlong_r", "addmagDist_r", "grac_r"):
        assert arm(m, "hip_add_r") > 0.01, m                                # hip adductors
    assert arm("vasmed_l", "knee_flex_l", {"knee_flex_l": math.radians(30)}) == pytest.approx(
        arm("vasmed_r", "knee_flex_r", bent), rel=1e-9)


def test_ligament_slack_lengths_from_reference_strain(model):
    spec = load_generic_spec()
    for name, lig in model.ligaments.items():
        e_ref = spec["ligaments"][name[:-2] + "_r"]["reference_strain"]
        assert _length(model, lig.path) / lig.slack_length - 1 == pytest.approx(e_ref, abs=1e-12)
        assert lig.transition_strain == 0.06 and lig.linear_stiffness > 0
        assert 0.015 < lig.slack_length < 0.12
    # cruciates cross: ACL runs anteriorly to the tibia, PCL posteriorly
    acl = model.ligaments["ACLam1_r"].path.points
    pcl = model.ligaments["PCLal1_r"].path.points
    assert acl[1].location[0] > 0.01 and pcl[1].location[0] < -0.01


def test_write_osim_round_trip(model, tmp_path):
    out = write_osim(model, tmp_path / "generic.osim")
    assert out.is_file() and not (tmp_path / "generic.osim.tmp").exists()
    back = parse_osim(out)
    assert back.skipped == [] and back.warnings == []
    assert list(back.coordinates) == list(model.coordinates)
    assert back.joint_order == model.joint_order
    assert back.summary()["muscles"] == 68 and back.summary()["ligaments"] == 36
    rng = np.random.default_rng(11)
    q = np.array([rng.uniform(*c.range, size=25) for c in model.coordinates.values()]).T
    A, B = body_transforms(model, q), body_transforms(back, q)
    for body in model.bodies:
        assert np.allclose(A[body], B[body], atol=1e-12), body
    assert np.allclose(marker_positions(model, q), marker_positions(back, q), atol=1e-12)
    for name, mu in model.muscles.items():
        other = back.muscles[name]
        a, _ = path_point_positions(model, mu.path, q)
        b, _ = path_point_positions(back, other.path, q)
        assert np.allclose(a, b, atol=1e-12)
        assert [w.wrap_object for w in other.path.wraps] == [w.wrap_object for w in mu.path.wraps]
        for attr in ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length",
                     "pennation_angle_at_optimal"):
            assert getattr(other, attr) == pytest.approx(getattr(mu, attr), rel=1e-12)
        assert other.curves.get("FiberForceLengthCurve") == mu.curves.get("FiberForceLengthCurve"), name
    for name, lig in model.ligaments.items():
        assert back.ligaments[name].slack_length == pytest.approx(lig.slack_length, rel=1e-12)
        assert back.ligaments[name].linear_stiffness == lig.linear_stiffness
    for body in model.bodies:
        assert back.bodies[body].mass == pytest.approx(model.bodies[body].mass, rel=1e-12)
        assert np.allclose(back.bodies[body].inertia, model.bodies[body].inertia, rtol=1e-12, atol=0)
    for name, c in model.coordinates.items():
        assert back.coordinates[name].default_value == pytest.approx(c.default_value, abs=1e-15)
        assert back.coordinates[name].locked == c.locked
    assert [(c.dependent, c.enforced) for c in back.constraints] == [(c.dependent, c.enforced)
                                                                     for c in model.constraints]
    w, wb = model.wrap_objects["Gastroc_at_condyles_r"], back.wrap_objects["Gastroc_at_condyles_r"]
    assert np.allclose(w.transform, wb.transform) and wb.dimensions == pytest.approx(w.dimensions)
    # the YAML can be written directly too
    out2 = write_osim(None, tmp_path / "from_yaml.osim", secondary="free")
    assert not any(c.enforced for c in parse_osim(out2).constraints)


def test_scaling_to_another_subject(model):
    small = load_generic_model(mass_kg=60.0, height_m=1.60)
    k, km = 1.60 / 1.75, 60.0 / 75.0
    assert sum(b.mass for b in small.bodies.values()) == pytest.approx(60.0, abs=1e-3)
    lengths, small_lengths = (generic_model_summary(m)["segment_lengths"] for m in (model, small))
    for key, v in lengths.items():
        assert small_lengths[key] == pytest.approx(v * k, rel=1e-9)
    for name, mk in model.markers.items():
        assert np.allclose(small.markers[name].location_in_body, mk.location_in_body * k, atol=1e-12)
    for name, j in model.joints.items():
        assert np.allclose(small.joints[name].parent_offset[:3, 3], j.parent_offset[:3, 3] * k, atol=1e-12)
    for name, mu in model.muscles.items():
        assert small.muscles[name].optimal_fiber_length == pytest.approx(mu.optimal_fiber_length * k, rel=1e-9)
        assert small.muscles[name].tendon_slack_length == pytest.approx(mu.tendon_slack_length * k, rel=1e-9)
        assert small.muscles[name].max_isometric_force == mu.max_isometric_force
    for name, lig in model.ligaments.items():
        assert small.ligaments[name].slack_length == pytest.approx(lig.slack_length * k, rel=1e-9)
    for name, b in model.bodies.items():
        assert small.bodies[name].mass == pytest.approx(b.mass * km, rel=1e-12)
        assert np.allclose(small.bodies[name].mass_center, b.mass_center * k)
        assert np.allclose(small.bodies[name].inertia, b.inertia * km * k ** 2)
    assert default_coordinates(small)["pelvis_ty"] == pytest.approx(default_coordinates(model)["pelvis_ty"] * k)
    # coupled translations scale with the subject, rotations do not
    q = {"knee_flex_r": 1.2}
    v, vs = coordinate_values(model, q)[0], coordinate_values(small, q)[0]
    assert vs["pf_tx_r"][0] == pytest.approx(v["pf_tx_r"][0] * k)
    assert vs["pf_flex_r"][0] == pytest.approx(v["pf_flex_r"][0])
    ps = body_transforms(small, q)
    pr = body_transforms(model, q)
    assert np.allclose(ps["talus_r"][:3, 3], pr["talus_r"][:3, 3] * k, atol=1e-12)


def test_bad_input_names_file_and_field(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_generic_model(tmp_path / "missing.yaml")
    spec = yaml.safe_load(DEFAULT_YAML.read_text())
    del spec["muscles"]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(spec))
    with pytest.raises(InputError, match="bad.yaml: muscles"):
        load_generic_model(bad)
    spec = yaml.safe_load(DEFAULT_YAML.read_text())
    spec["muscles"]["vasmed_r"]["path"][0][0] = "femur_x"
    bad.write_text(yaml.safe_dump(spec))
    with pytest.raises(InputError, match="muscles/vasmed_r/path/0"):
        load_generic_model(bad)
    spec = yaml.safe_load(DEFAULT_YAML.read_text())
    spec["muscles"]["vasmed_r"]["fiber_force_length_curve"] = {"strain_at_zero_force": 0.9,
                                                             "strain_at_one_norm_force": 0.7}
    bad.write_text(yaml.safe_dump(spec))
    with pytest.raises(InputError, match="muscles/vasmed_r/fiber_force_length_curve.*strain_at_zero_force < "):
        load_generic_model(bad)
    with pytest.raises(InputError, match="secondary"):
        load_generic_model(secondary="loose")
    with pytest.raises(InputError, match="height"):
        load_generic_model(height_m=-1.0)
