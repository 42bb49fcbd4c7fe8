"""Blankevoort ligament law: analytic values, continuity, energy, bundles."""

import numpy as np
import pytest

from kneeflow.knee.ligaments import (StrandSet, bundle_name, ligament_energy, ligament_force,
                                     ligament_force_derivative, slack_length_from_reference_strain)


@pytest.mark.parametrize("strain, expected", [(0.03, 6.15), (0.06, 24.60), (0.10, 57.40), (0.0, 0.0), (-0.05, 0.0)])
def test_force_values_of_the_issue(strain, expected):
    slack = 0.030
    assert ligament_force(slack * (1 + strain), slack, 820.0) == pytest.approx(expected, abs=1e-9)


def test_force_is_continuous_with_continuous_slope_at_the_transition():
    slack, k, et = 0.03, 820.0, 0.06
    l_t = slack * (1 + et)
    below, above = ligament_force([l_t - 1e-9, l_t + 1e-9], slack, k)
    assert above - below == pytest.approx(0.0, abs=1e-4)  # slope k / l0 = 2.7e4 N/m over 2e-9 m
    d = ligament_force_derivative([l_t - 1e-12, l_t + 1e-12], slack, k)
    assert d[0] == pytest.approx(d[1], rel=1e-6)
    assert d[1] == pytest.approx(k / slack)


def test_derivative_and_energy_match_finite_differences():
    slack, k = 0.03, 820.0
    lengths = slack * (1 + np.linspace(-0.02, 0.15, 41))
    h = 1e-8
    fd = (ligament_force(lengths + h, slack, k) - ligament_force(lengths - h, slack, k)) / (2 * h)
    np.testing.assert_allclose(ligament_force_derivative(lengths, slack, k), fd, rtol=1e-5, atol=1e-3)
    de = (ligament_energy(lengths + h, slack, k) - ligament_energy(lengths - h, slack, k)) / (2 * h)
    np.testing.assert_allclose(de, ligament_force(lengths, slack, k), rtol=1e-5, atol=1e-6)


def test_slack_length_from_reference_strain():
    assert slack_length_from_reference_strain(0.0315, 0.05) == pytest.approx(0.03)


def test_bundle_names_and_bundle_properties():
    assert [bundle_name(n) for n in ("MCLs12", "PT3", "ITB_r", "pCAP1", "ACLam")] == \
        ["MCLs", "PT", "ITB_r", "pCAP", "ACLam"]
    strands = StrandSet(["MCLs1", "MCLs2", "LCL1"], ["MCLs", "MCLs", "LCL"], [100.0, 300.0, 50.0],
                        [0.05, 0.06, 0.04], 0.06)
    ref = np.array([0.052, 0.063, 0.041])
    new = strands.with_bundle_properties(ref, stiffness_n={"MCLs": 2000.0}, reference_strain={"LCL": 0.02})
    np.testing.assert_allclose(new.stiffness_n, [500.0, 1500.0, 50.0])
    assert new.reference_strains(ref)["LCL"] == pytest.approx(0.02)
    np.testing.assert_allclose(new.slack_length_m[:2], [0.05, 0.06])
    forces = new.bundle_forces(ref)
    assert forces["LCL"] == pytest.approx(ligament_force(0.041, 0.041 / 1.02, 50.0))
    with pytest.raises(KeyError, match="unknown ligament bundle 'ACL'"):
        strands.with_bundle_properties(ref, stiffness_n={"ACL": 1.0})


def test_bundle_reference_strain_keeps_the_strands_deviations():
    """Strands of one bundle at 0.04 and 0.06 (mean 0.05): the bundle set to 0.08 puts them at 0.07
    and 0.09; a given pattern (strains before an attachment move) is used instead of the current."""
    strands = StrandSet(["MCLs1", "MCLs2"], ["MCLs", "MCLs"], [100.0, 100.0], [0.05, 0.05], 0.06)
    ref = np.array([0.052, 0.053])
    new = strands.with_bundle_properties(ref, reference_strain={"MCLs": 0.08})
    np.testing.assert_allclose(new.strains(ref), [0.07, 0.09], atol=1e-14)
    assert new.reference_strains(ref)["MCLs"] == pytest.approx(0.08)
    pattern = np.array([0.01, 0.03])                        # deviations -0.01, +0.01 as well
    moved = np.array([0.054, 0.055])
    np.testing.assert_allclose(strands.with_bundle_properties(moved, reference_strain={"MCLs": 0.08},
                                                              strain_pattern=pattern).strains(moved),
                               [0.07, 0.09], atol=1e-14)
