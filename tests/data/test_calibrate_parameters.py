"""Calibration parameters on DM.osim's bundles: bounds from config, checks, application."""

import numpy as np
import pytest

from kneeflow.errors import InputError

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def dm_knee(dm_dir):
    from kneeflow.knee.model import knee_from_osim
    return knee_from_osim(dm_dir / "DM.osim", contact="none")


def test_parameter_space_from_config(dm_knee):
    from kneeflow.calibrate.parameters import nominal_values, parameter_space

    space = parameter_space([
        {"bundle": "PCLpm", "property": "stiffness", "lower": 1000, "upper": 6000, "sd": 500},
        {"bundle": "PCLpm", "property": "reference_stretch", "lower": 0.85, "upper": 1.15},
        {"bundle": "MCLs", "property": "stiffness", "relative": [0.5, 2.0]},
    ], dm_knee)
    assert [p.name for p in space] == ["PCLpm.stiffness", "PCLpm.reference_strain", "MCLs.stiffness"]
    assert space[1].lower == pytest.approx(-0.15) and space[1].upper == pytest.approx(0.15)
    assert space[1].sd == pytest.approx(0.075)                    # a quarter of the range
    nominal = nominal_values(dm_knee)["MCLs"]["stiffness"]
    assert space[2].lower == pytest.approx(0.5 * nominal) and space[2].upper == pytest.approx(2 * nominal)


@pytest.mark.parametrize("entry, field", [
    ({"bundle": "PCLpm", "property": "stiffness", "lower": 6000, "upper": 1000}, r"parameters\[0\]: expected lower < upper"),
    ({"bundle": "ACLxx", "property": "stiffness", "lower": 1, "upper": 2}, r"parameters\[0\]\.bundle"),
    ({"bundle": "PCLpm", "property": "toughness", "lower": 1, "upper": 2}, r"parameters\[0\]\.property"),
    ({"bundle": "PCLpm", "property": "stiffness", "lower": -5, "upper": 2}, r"non-negative stiffness"),
    ({"bundle": "PCLpm", "property": "stiffness", "lower": "a", "upper": 2}, r"parameters\[0\]\.lower"),
])
def test_bad_parameter_entries(dm_knee, entry, field):
    from kneeflow.calibrate.parameters import parameter_space
    with pytest.raises(InputError, match=field):
        parameter_space([entry], dm_knee)


def test_applied_reference_strain_and_stiffness(dm_knee):
    from kneeflow.calibrate.parameters import apply_parameters, nominal_values

    knee = apply_parameters(dm_knee, {"PCLpm.reference_strain": 0.031, "MCLs.stiffness": 5000.0})
    values = nominal_values(knee)
    assert values["PCLpm"]["reference_strain"] == pytest.approx(0.031, abs=1e-12)
    assert values["MCLs"]["stiffness"] == pytest.approx(5000.0)
    untouched = [b for b in values if b not in ("PCLpm", "MCLs")]
    before = nominal_values(dm_knee)
    assert all(values[b] == before[b] for b in untouched)
    assert dm_knee.strands is not knee.strands                      # the original is unchanged
    with pytest.raises(InputError, match="bundles of the knee"):
        apply_parameters(dm_knee, {"NOPE.stiffness": 1.0})
    from kneeflow.calibrate.parameters import split_parameters
    with pytest.raises(InputError, match=r"^calibrated.yaml: parameters NOPE: expected bundles of the knee .* "
                                         r"\(found not in the knee\)"):
        split_parameters(dm_knee, {"NOPE.stiffness": 1.0}, "calibrated.yaml")


def test_reference_strain_shifts_the_bundle_keeping_its_strands_pattern(dm_knee):
    """DM's patellar tendon strands differ in reference strain (0.029-0.033): a bundle value
    shifts them all by the same amount, and the nominal values reproduce the model exactly."""
    from kneeflow.calibrate.parameters import apply_parameters, nominal_values

    q = dm_knee.coordinate_matrix(dm_knee.osim.coordinates[dm_knee.flexion].default_value,
                                  dm_knee.default_secondary()[None])
    lengths = dm_knee.ligament_paths.lengths(q)[0]
    before = dm_knee.strands.strains(lengths)
    pt = dm_knee.strands.bundles["PT"]
    assert np.ptp(before[pt]) > 1e-3                                 # a real within-bundle pattern
    mean = nominal_values(dm_knee)["PT"]["reference_strain"]
    shifted = apply_parameters(dm_knee, {"PT.reference_strain": mean + 0.01})
    np.testing.assert_allclose(shifted.strands.strains(lengths)[pt], before[pt] + 0.01, atol=1e-12)
    nominal = apply_parameters(dm_knee, {f"{b}.reference_strain": v["reference_strain"]
                                         for b, v in nominal_values(dm_knee).items()})
    np.testing.assert_allclose(nominal.strands.slack_length_m, dm_knee.strands.slack_length_m, rtol=1e-11)
    # a moved bundle keeps each strand's own reference strain
    moved = apply_parameters(dm_knee, {"PT.tibial_offset_ap_m": 0.002})
    np.testing.assert_allclose(moved.strands.strains(moved.ligament_paths.lengths(q)[0])[pt], before[pt], atol=1e-12)


def test_attachment_offsets_move_the_bundle_along_the_bone_axis(dm_knee):
    from kneeflow.calibrate.parameters import apply_parameters, nominal_values, parameter_space

    space = parameter_space([{"bundle": "PCLpm", "property": "tibial_offset_ap_mm", "lower": -4, "upper": 4}], dm_knee)
    assert space[0].name == "PCLpm.tibial_offset_ap_m" and space[0].upper == pytest.approx(0.004)
    moved = apply_parameters(dm_knee, {"PCLpm.tibial_offset_ap_m": 0.003})
    name = [n for n, b in zip(dm_knee.strands.names, dm_knee.strands.bundle) if b == "PCLpm"][0]

    def tibial_point(knee):
        point = [p for p in knee.osim.ligaments[name].path.points if p.body == knee.tibia][0]
        return point.frame_in_body[:3, :3] @ point.location + point.frame_in_body[:3, 3]

    np.testing.assert_allclose(tibial_point(moved) - tibial_point(dm_knee), [0.003, 0.0, 0.0], atol=1e-12)
    # the bundle keeps its reference strain; other bundles and the original knee are untouched
    assert nominal_values(moved)["PCLpm"]["reference_strain"] == pytest.approx(
        nominal_values(dm_knee)["PCLpm"]["reference_strain"], abs=1e-12)
    q = dm_knee.coordinate_matrix(0.5, dm_knee.default_secondary()[None])
    before, after = dm_knee.ligament_paths.lengths(q)[0], moved.ligament_paths.lengths(q)[0]
    changed = np.flatnonzero(np.abs(after - before) > 1e-9)
    assert changed.size and {dm_knee.strands.bundle[i] for i in changed} == {"PCLpm"}
