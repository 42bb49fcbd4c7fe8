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
