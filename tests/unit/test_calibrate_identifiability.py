"""Linearised identifiability (kneeflow.calibrate.identifiability) against analytic answers."""
import numpy as np
import pytest

from kneeflow.calibrate.identifiability import (MAX_SLOPE_CHANGE, Z_95, identifiable_combinations,
                                               one_sided_slopes, parameter_identifiability, sensitivity_jacobian,
                                               slope_change)

N = 20
SIGMA = 0.3


def _residual(seed=0):
    """n residuals with RMS exactly SIGMA * sqrt(1 - p / N) for p = 2 (so the estimate is SIGMA)."""
    r = np.random.default_rng(seed).standard_normal(N)
    return r / np.sqrt(np.mean(r ** 2)) * SIGMA * np.sqrt(1 - 2 / N)


def test_orthogonal_effects_give_the_textbook_standard_errors():
    a = np.ones(N) * 10.0                      # 10 mm per unit of a, every frame
    b = np.linspace(-1, 1, N) * 5.0            # a ramp, orthogonal to the constant
    table = parameter_identifiability(["a", "b"], {"a": 0.0, "b": 0.0}, {"a": 0.01, "b": 0.01},
                                      {"ap": _residual()}, {"a": {"ap": a}, "b": {"ap": b}}).set_index("parameter")
    assert table.loc["a", "standard_error"] == pytest.approx(SIGMA / np.sqrt(a @ a), rel=1e-9)
    assert table.loc["b", "standard_error"] == pytest.approx(SIGMA / np.sqrt(b @ b), rel=1e-9)
    assert table.loc["a", "standard_error_alone"] == pytest.approx(table.loc["a", "standard_error"], rel=1e-9)
    assert abs(table.loc["a", "strongest_correlation"]) < 1e-12
    # a: 1.96 * 0.3 / 44.7 = 0.0131 > 0.01; b: 1.96 * 0.3 / 16.2 = 0.036
    assert table.loc["a", "half_width_95"] == pytest.approx(Z_95 * SIGMA / np.sqrt(a @ a))
    assert not table["identifiable"].any()
    loose = parameter_identifiability(["a", "b"], {"a": 0.0, "b": 0.0}, {"a": 0.01, "b": 0.01},
                                      {"ap": _residual()}, {"a": {"ap": a}, "b": {"ap": b}}, within_sd=2.0)
    assert loose.set_index("parameter")["identifiable"].to_dict() == {"a": True, "b": False}


def test_parameters_that_trade_off_are_not_identifiable_though_each_alone_is():
    a = np.linspace(0, 1, N) * 20.0
    b = -2.0 * a + 1e-9 * np.arange(N)          # the same effect: only a combination is determined
    table = parameter_identifiability(["a", "b"], {"a": 0.0, "b": 0.0}, {"a": 0.02, "b": 0.02},
                                      {"ap": _residual(1)}, {"a": {"ap": a}, "b": {"ap": b}}).set_index("parameter")
    assert table.loc["a", "standard_error_alone"] * 1.96 < 0.02            # a one-at-a-time step sees it
    assert table.loc["a", "standard_error"] > 100 * table.loc["a", "standard_error_alone"]
    assert not table["identifiable"].any()
    assert table.loc["a", "correlated_with"] == "b" and table.loc["a", "strongest_correlation"] > 0.99


def test_two_dofs_each_weighted_by_its_own_residual_noise():
    a_ap, a_ie = np.ones(N), np.ones(N) * 2.0
    r_ap, r_ie = _residual(2) / SIGMA * 0.5, _residual(3) / SIGMA * 0.1     # sigma 0.5 mm, 0.1 deg (p = 2 below)
    table = parameter_identifiability(["a", "c"], {"a": 0.0, "c": 0.0}, {"a": 1.0, "c": 1.0},
                                      {"ap": r_ap, "ie": r_ie},
                                      {"a": {"ap": a_ap, "ie": a_ie}, "c": {"ap": np.linspace(-1, 1, N), "ie": np.zeros(N)}})
    # N = 40 observations, p = 2: sigma_d = RMS_d / sqrt(1 - 2/40)
    s_ap = 0.5 * np.sqrt(1 - 2 / N) / np.sqrt(1 - 2 / (2 * N))
    s_ie = 0.1 * np.sqrt(1 - 2 / N) / np.sqrt(1 - 2 / (2 * N))
    fisher = N / s_ap ** 2 + 4 * N / s_ie ** 2
    assert table.attrs["residual_sd"]["ap"] == pytest.approx(s_ap)
    assert table.set_index("parameter").loc["a", "standard_error"] == pytest.approx(1 / np.sqrt(fisher), rel=1e-9)


def test_a_parameter_without_a_usable_step_is_reported_not_estimable():
    table = parameter_identifiability(["a", "b"], {"a": 0.0, "b": 0.0}, {"a": 1.0, "b": 1.0},
                                      {"ap": _residual()}, {"a": {"ap": np.ones(N)}, "b": None}).set_index("parameter")
    assert not table.loc["b", "identifiable"] and np.isinf(table.loc["b", "standard_error"])
    assert "no sensitivity step" in table.loc["b", "note"]
    assert table.loc["a", "identifiable"]


def test_sensitivity_jacobian_central_one_sided_and_unmoved():
    base = np.array([1.0, 2.0])
    plus, minus = base + np.array([0.2, 0.4]), base - np.array([0.2, 0.4])
    np.testing.assert_allclose(sensitivity_jacobian(0.5, base, [(0.4, minus), (0.6, plus)]), [2.0, 4.0])
    # the + step clipped onto the calibrated value (at the upper bound): one-sided from below
    np.testing.assert_allclose(sensitivity_jacobian(0.5, base, [(0.4, minus), (0.5, base)]), [2.0, 4.0])
    assert sensitivity_jacobian(0.5, base, [(0.5, base), (0.5, base)]) is None


def test_a_parameter_without_effect_leaves_the_others_estimable():
    a = np.ones(N) * 10.0
    table = parameter_identifiability(["a", "slack"], {"a": 0.0, "slack": 0.0}, {"a": 0.01, "slack": 0.01},
                                      {"ap": _residual()}, {"a": {"ap": a}, "slack": {"ap": np.zeros(N)}})
    table = table.set_index("parameter")
    assert np.isinf(table.loc["slack", "standard_error"]) and not table.loc["slack", "identifiable"]
    assert table.loc["a", "standard_error"] == pytest.approx(SIGMA / np.sqrt(a @ a), rel=1e-9)


def test_a_stated_measurement_noise_floors_the_residual_noise():
    """A fit whose residuals are smaller than the stated noise (it followed part of it) is
    weighted by the stated noise: the standard error grows by their ratio; a larger residual
    noise is kept."""
    a = np.ones(N) * 10.0
    b = np.linspace(-1, 1, N) * 5.0
    args = (["a", "b"], {"a": 0.0, "b": 0.0}, {"a": 0.01, "b": 0.01}, {"ap": _residual() * 0.5},
            {"a": {"ap": a}, "b": {"ap": b}})
    fitted = parameter_identifiability(*args).set_index("parameter")
    floored = parameter_identifiability(*args, noise_floor={"ap": SIGMA}).set_index("parameter")
    assert floored.attrs["residual_sd"]["ap"] == SIGMA
    assert floored.loc["a", "standard_error"] == pytest.approx(2 * fitted.loc["a", "standard_error"], rel=1e-9)
    assert fitted.loc["a", "identifiable"] and not floored.loc["a", "identifiable"]   # 1.96 x 0.15 / 44.7 <= 0.01 < 1.96 x 0.3 / 44.7
    low = parameter_identifiability(*args, noise_floor={"ap": 0.01}).set_index("parameter")
    assert low.loc["a", "standard_error"] == pytest.approx(fitted.loc["a", "standard_error"], rel=1e-12)


def test_a_parameter_left_at_a_bound_is_not_identifiable_and_if_inert_the_others_are_conditional():
    """The demo at 2.5 deg frames: LCL at its lower bound (slack, no effect) made MCLs look
    identifiable (half-width 0.012) with an error of 0.024, the LCL-MCLs trade-off unseen there."""
    a = np.ones(N) * 10.0
    b = np.linspace(-1, 1, N) * 5.0
    args = (["a", "b"], {"a": 0.0, "b": 0.0}, {"a": 0.01, "b": 0.01}, {"ap": _residual()})
    strong = parameter_identifiability(*args, {"a": {"ap": a}, "b": {"ap": b * 10}}, within_sd=2.0).set_index("parameter")
    assert strong["identifiable"].all()
    # b pinned at a bound where it acts: b not identifiable, a still is
    pinned = parameter_identifiability(*args, {"a": {"ap": a}, "b": {"ap": b * 10}}, within_sd=2.0,
                                       at_bound={"b": "upper"}).set_index("parameter")
    assert pinned.loc["a", "identifiable"] and not pinned.loc["b", "identifiable"]
    assert "upper bound" in pinned.loc["b", "note"]
    # b at a bound with no effect there: a is conditional on it, not shown identifiable
    inert = parameter_identifiability(*args, {"a": {"ap": a}, "b": {"ap": b * 1e-6}}, within_sd=2.0,
                                      at_bound={"b": "lower"}).set_index("parameter")
    assert not inert["identifiable"].any()
    assert "conditional on b" in inert.loc["a", "note"]
    # the same inert b away from its bounds leaves a identifiable (the linear view)
    free = parameter_identifiability(*args, {"a": {"ap": a}, "b": {"ap": b * 1e-6}}, within_sd=2.0).set_index("parameter")
    assert free.loc["a", "identifiable"]


def test_one_sided_slopes_and_the_slope_change_of_a_quadratic_response():
    """m = a d + b d^2 at d = -h, 0, +h: J- = a - b h, J+ = a + b h, slope change b h / a."""
    a, b, h = np.linspace(1.0, 2.0, N), np.linspace(1.0, 2.0, N) * 5.0, 0.02      # b h / a = 0.1
    model = lambda d: a * d + b * d * d
    minus, plus = one_sided_slopes(0.3, model(0.0), [(0.3 - h, model(-h)), (0.3 + h, model(h))])
    np.testing.assert_allclose(minus, a - b * h)
    np.testing.assert_allclose(plus, a + b * h)
    assert slope_change(minus, plus) == pytest.approx(0.1)
    # a step clipped onto the calibrated value (at a bound) or a failed one: no two sides
    assert one_sided_slopes(0.3, model(0.0), [(0.3 - h, model(-h)), (0.3, model(0.0))]) is None
    assert one_sided_slopes(0.3, model(0.0), [(0.3 + h, model(h))]) is None
    assert slope_change(np.zeros(N), np.zeros(N)) == 0.0                 # no effect either side
    assert np.isinf(slope_change(np.ones(N), -np.ones(N)))                # the two slopes cancel


def test_a_response_that_is_not_linear_over_one_sd_is_not_identifiable():
    """The FE demo calibration: MCLs' +1 sd run jumped to another equilibrium branch (objective
    +7.1), which read as a steep slope gave a half-width of 0.0013 of a 0.02 sd."""
    a = np.ones(N) * 10.0
    b = np.linspace(-1, 1, N) * 5.0
    args = (["a", "b"], {"a": 0.0, "b": 0.0}, {"a": 0.01, "b": 0.01}, {"ap": _residual()})
    jumped = a * 40.0                                     # +1 sd: a jump 40 x the -1 sd side's change
    jacobians = {"a": {"ap": (a + jumped) / 2.0}, "b": {"ap": b * 10}}
    linear_view = parameter_identifiability(*args, jacobians, within_sd=2.0).set_index("parameter")
    assert linear_view["identifiable"].all()              # what the central difference alone says
    sides = {"a": {"ap": (a, jumped)}, "b": {"ap": (b * 10 * 0.9, b * 10 * 1.1)}}   # b: slope change 0.1
    table = parameter_identifiability(*args, jacobians, within_sd=2.0, one_sided=sides).set_index("parameter")
    assert table.loc["a", "slope_change"] == pytest.approx(39.0 / 41.0)
    assert not table.loc["a", "identifiable"] and "not linear over +-1 sd" in table.loc["a", "note"]
    assert table.loc["b", "slope_change"] == pytest.approx(0.1) and table.loc["b", "identifiable"]
    # a bundle slack below the calibrated value: no change on that side, slope change 1
    slack = parameter_identifiability(*args, jacobians, within_sd=2.0,
                                      one_sided={"a": {"ap": (np.zeros(N), a * 2)}}).set_index("parameter")
    assert slack.loc["a", "slope_change"] == pytest.approx(1.0) and 1.0 > MAX_SLOPE_CHANGE
    assert not slack.loc["a", "identifiable"] and np.isnan(slack.loc["b", "slope_change"])
    # the threshold is a parameter: a looser one keeps the slack-sided a
    loose = parameter_identifiability(*args, jacobians, within_sd=2.0, max_slope_change=1.5,
                                      one_sided={"a": {"ap": (np.zeros(N), a * 2)}}).set_index("parameter")
    assert loose.loc["a", "identifiable"]


def _combinations(names, sd, residuals, jacobians, **kwargs):
    values = {n: 0.0 for n in names}
    table = parameter_identifiability(names, values, sd, residuals, jacobians, **kwargs)
    return table.set_index("parameter"), identifiable_combinations(table)


def test_two_parameters_with_one_effect_identify_their_sum_not_each():
    """The demo's PCL pair: each alone well seen, together only their sum. Columns a and a: in sd
    units the information is (sd |a| / sigma)^2 [[1, 1], [1, 1]], its stiff direction (1, 1) / sqrt 2
    with half-width 1.96 sigma / (sqrt 2 sd |a|), its sloppy one unseen."""
    a = np.linspace(0.5, 1.5, N) * 20.0
    b = a * (1.0 + 1e-7 * np.arange(N))
    table, combos = _combinations(["a", "b"], {"a": 0.02, "b": 0.02}, {"ap": _residual()},
                                  {"a": {"ap": a}, "b": {"ap": b}})
    assert not table["identifiable"].any()                        # each alone: not identifiable
    stiff = combos.iloc[0]
    assert stiff["combination"] == 1 and stiff["identifiable"] and stiff["note"] == ""
    np.testing.assert_allclose([stiff["a"], stiff["b"]], [2 ** -0.5, 2 ** -0.5], atol=1e-6)
    assert stiff["half_width_95_sd"] == pytest.approx(Z_95 * SIGMA / (np.sqrt(2) * 0.02 * np.linalg.norm(a)), rel=1e-5)
    sloppy = combos.iloc[1]
    assert not sloppy["identifiable"] and sloppy["half_width_95_sd"] > 100
    assert abs(sloppy["a"] + sloppy["b"]) < 1e-6                   # the difference
    # orthogonal effects: the combinations are the parameters themselves
    _, plain = _combinations(["a", "c"], {"a": 0.02, "c": 0.02}, {"ap": _residual()},
                             {"a": {"ap": np.ones(N) * 10.0}, "c": {"ap": np.linspace(-1, 1, N) * 5.0}})
    np.testing.assert_allclose(np.abs(plain[["a", "c"]].to_numpy()), np.eye(2), atol=1e-12)


def test_a_combination_weighing_a_bounded_or_nonlinear_parameter_is_not_identifiable():
    a = np.linspace(0.5, 1.5, N) * 20.0
    b = np.linspace(-1, 1, N) * 20.0
    args = (["a", "b"], {"a": 0.02, "b": 0.02}, {"ap": _residual()}, {"a": {"ap": a}, "b": {"ap": b}})
    _, free = _combinations(*args)
    assert free["identifiable"].all()
    _, bounded = _combinations(*args, at_bound={"b": "upper"})
    weighs_b = bounded["b"].abs() >= 0.1
    assert not bounded.loc[weighs_b, "identifiable"].any() and bounded.loc[~weighs_b, "identifiable"].all()
    assert bounded.loc[weighs_b, "note"].str.contains("b \\(at its bound\\)").all()
    _, curved = _combinations(*args, one_sided={"b": {"ap": (np.zeros(N), b * 2)}})
    assert curved.loc[curved["b"].abs() >= 0.1, "note"].str.contains("not linear").all()
    # an inert parameter at a bound: every combination conditional on it
    _, inert = _combinations(["a", "c"], {"a": 0.02, "c": 0.02}, {"ap": _residual()},
                             {"a": {"ap": a}, "c": {"ap": b * 1e-6}}, at_bound={"c": "lower"})
    assert not inert["identifiable"].any() and inert["note"].str.contains("conditional on c").all()
