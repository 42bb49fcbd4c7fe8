"""Practical identifiability of calibrated parameters from the sensitivity runs (linearised).

The calibration fits parameters theta to measured kinematics y_d(t) (DOF d: mm or deg). Near the
optimum the model is linear in theta, m_d(t; theta) ~ m_d(t; theta*) + J_d(t) (theta - theta*),
with the Jacobian J from the sensitivity runs at theta* +- 1 sd of each parameter (central
differences; one-sided where a step is clipped at a bound). With residual noise sigma_d per DOF,
estimated from the calibrated fit as sigma_d^2 = RSS_d / (n_d (1 - p / N)) (the usual nonlinear
least-squares estimate, spread over the DOFs; N observations, p parameters), raised to the
measurement's stated noise where one is given (``noise_floor``: a fit that follows part of the
noise understates it, and so would overstate what the data identify), the Fisher
information is F = sum_d J_d^T J_d / sigma_d^2 and the linearised covariance of the estimate
C = F^-1 (Cramer-Rao; Bates & Watts 1988, *Nonlinear Regression Analysis*, ch. 2).

A parameter is *identifiable* when its 95 % confidence half-width 1.96 sqrt(C_jj) is at most
``within_sd`` times its literature standard deviation: the data narrow it to better than what is
known beforehand. The one-at-a-time error 1 / sqrt(F_jj) (the others held) is reported beside it:
where it is much smaller than sqrt(C_jj), the parameter trades off against another (the strongest
correlation C_ij / sqrt(C_ii C_jj) and its partner are reported), which a +-1 sd step alone
cannot show.

A parameter the calibration left at a bound of its range is not identifiable (its estimate is
the bound, not a minimum of the fit, and the linearisation does not describe it). Where such a
parameter has no effect there (even alone its half-width exceeds ``within_sd`` sd: e.g. a bundle
slack at its lowest reference strain), the data do not rule out its other values, where it acts
and would trade off against the others, which the linearisation at the bound cannot see; the
others are then reported as not identifiable either (conditional on it), not as identifiable.

A parameter whose response is not linear over +-1 sd is not identifiable either: with both steps
run, the one-sided slopes J- (from -1 sd) and J+ (from +1 sd), whitened by sigma_d and stacked
over the DOFs, give the slope change ||J+ - J-|| / ||J+ + J-||. For m = a d + b d^2 over a step h
it is b h / a, the relative error of the linear prediction at 1 sd; above
:data:`MAX_SLOPE_CHANGE` (the quadratic term more than half the linear one) the linearised
half-width does not describe the fit. This is what a bundle going slack on one side of the step,
or a step onto another equilibrium branch (one side's change far larger than the other's, seen
with finite-element contact), looks like; reading such a step as a steep slope would report a
narrow half-width the data do not give.

Where parameters trade off, the data may still fix *combinations* of them (:func:`identifiable_combinations`):
in units of each parameter's sd (z_j = theta_j / sd_j) the information is D F D (D = diag(sd)), and
its eigenvectors v_k are the directions the data see, each known to a 95 % half-width of
1.96 / sqrt(lambda_k) sd (the "stiff" and "sloppy" directions of Gutenkunst et al. 2007, PLoS
Comput Biol 3:e189; the same eigen-analysis underlies the collinearity index of Brun et al.
2001, Water Resour Res 37:1015). A combination z . v_k is identifiable when that half-width is at
most ``within_sd``, unless it weighs (|v_kj| >= :data:`COMBINATION_WEIGHT`) a parameter that is at a
bound or not linear over +-1 sd, or a parameter at a bound has no effect (as for the parameters).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

Z_95 = 1.959963984540054     # two-sided 95 % normal quantile
#: largest slope change ||J+ - J-|| / ||J+ + J-|| over +-1 sd for which the linearisation is used
#: (module docstring: the quadratic term at most half the linear one)
MAX_SLOPE_CHANGE = 0.5
#: a combination "weighs" a parameter whose coefficient is at least this (unit-norm combinations)
COMBINATION_WEIGHT = 0.1
#: the columns of :func:`identifiable_combinations` before the per-parameter coefficients
COMBINATION_META_COLUMNS = ("combination", "half_width_95_sd", "identifiable", "note")


def sensitivity_jacobian(calibrated_value: float, calibrated: np.ndarray,
                         steps: list[tuple[float, np.ndarray]]) -> np.ndarray | None:
    """d(model)/d(parameter) (observations,) from the runs ``steps`` [(value, model)] about the
    calibrated (value, model): central difference over the two farthest-apart values, one-sided
    when one step was clipped onto the calibrated value; None when no step moved the value."""
    points = [(float(calibrated_value), np.asarray(calibrated, float))]
    points += [(float(v), np.asarray(m, float)) for v, m in steps if m is not None]
    values = np.array([v for v, _ in points])
    low, high = int(np.argmin(values)), int(np.argmax(values))
    if values[high] - values[low] <= 1e-12:
        return None
    return (points[high][1] - points[low][1]) / (values[high] - values[low])


def one_sided_slopes(calibrated_value: float, calibrated: np.ndarray,
                     steps: list[tuple[float, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
    """(J-, J+): d(model)/d(parameter) (observations,) from the calibrated (value, model) to the
    step below and to the step above it, for the slope change of the module docstring; None
    unless ``steps`` [(value, model)] has one step on each side (a failed or clipped step: None)."""
    value0, model0 = float(calibrated_value), np.asarray(calibrated, float)
    below = [(v, m) for v, m in steps if m is not None and v < value0 - 1e-12]
    above = [(v, m) for v, m in steps if m is not None and v > value0 + 1e-12]
    if not below or not above:
        return None
    (v_minus, m_minus), (v_plus, m_plus) = below[0], above[0]
    return ((model0 - np.asarray(m_minus, float)) / (value0 - float(v_minus)),
            (np.asarray(m_plus, float) - model0) / (float(v_plus) - value0))


def slope_change(minus: np.ndarray, plus: np.ndarray) -> float:
    """||J+ - J-|| / ||J+ + J-|| (module docstring); 0 when neither step changed anything, inf when
    the two slopes cancel."""
    difference, total = float(np.linalg.norm(plus - minus)), float(np.linalg.norm(plus + minus))
    if difference == 0.0:
        return 0.0
    return difference / total if total > 0.0 else np.inf


def fisher_information(names: list[str], residuals: dict, jacobians: dict,
                       noise_floor: dict | None = None) -> tuple[list[str], np.ndarray, dict]:
    """(usable parameters, Fisher information F over them, sigma_d per DOF) of the module
    docstring; ``residuals``, ``jacobians`` and ``noise_floor`` as :func:`parameter_identifiability`'s.
    A parameter is usable when it has a Jacobian for every DOF."""
    dofs = list(residuals)
    n_obs = sum(len(np.asarray(residuals[d])) for d in dofs)
    usable = [p for p in names if jacobians.get(p) is not None and all(jacobians[p].get(d) is not None for d in dofs)]
    dof_factor = max(1.0 - len(usable) / n_obs, 1.0 / n_obs) if n_obs else 1.0
    floor = noise_floor or {}
    sigma = {d: max(float(np.sqrt(np.mean(np.square(residuals[d])) / dof_factor)), float(floor.get(d, 0.0)), 1e-12)
             for d in dofs}
    if not usable:
        return usable, np.zeros((0, 0)), sigma
    J = np.vstack([np.column_stack([np.asarray(jacobians[q][d], float) for q in usable]) / sigma[d] for d in dofs])
    return usable, J.T @ J, sigma


def parameter_identifiability(names: list[str], values: dict, prior_sd: dict, residuals: dict,
                              jacobians: dict, within_sd: float = 1.0, noise_floor: dict | None = None,
                              at_bound: dict | None = None, one_sided: dict | None = None,
                              max_slope_change: float = MAX_SLOPE_CHANGE) -> pd.DataFrame:
    """The identifiability table (module docstring).

    ``residuals``: DOF -> calibrated model minus measured (frames,), mm or deg; ``jacobians``:
    parameter -> DOF -> d(model)/d(parameter) (frames,) or None (not estimable: no step moved it,
    or a step failed). Returns one row per parameter: value, prior_sd, standard_error,
    standard_error_alone, half_width_95, strongest_correlation, correlated_with, identifiable
    (with ``within_sd`` and a note), slope_change, at_bound ("", "lower", "upper");
    ``attrs["residual_sd"]``: sigma_d per DOF; ``attrs["conditional_on"]``: the inert bounded
    parameters the others are conditional on; ``attrs["fisher"]``: (usable parameters, F) of
    :func:`fisher_information`, for :func:`identifiable_combinations`. ``noise_floor``:
    DOF -> the measurement's noise sd (mm, deg), a lower bound of sigma_d. ``at_bound``:
    parameter -> "lower" or "upper" for those the calibration left at a bound (module docstring).
    ``one_sided``: parameter -> DOF -> (J-, J+) (:func:`one_sided_slopes`) where both steps ran;
    a parameter whose slope change exceeds ``max_slope_change`` is not identifiable (the table's
    ``slope_change`` column; NaN where not both steps ran).
    """
    dofs = list(residuals)
    usable, F, sigma = fisher_information(names, residuals, jacobians, noise_floor)
    p = len(usable)
    if p:
        # null directions of F (combinations the data do not see); a parameter with a component
        # along one has an infinite variance, the others the pseudo-inverse's
        values_, vectors = np.linalg.eigh(F)
        null = vectors[:, values_ <= 1e-10 * max(values_.max(), 1e-300)]
        unseen = np.abs(null).max(axis=1) > 1e-6 if null.size else np.zeros(p, bool)
        C = np.linalg.pinv(F, rcond=1e-10, hermitian=True)
    else:
        F = C = np.zeros((0, 0))
        unseen = np.zeros(0, bool)
    rows = []
    for name in names:
        row = {"parameter": name, "value": float(values[name]), "prior_sd": float(prior_sd[name]),
               "within_sd": float(within_sd), "slope_change": np.nan, "at_bound": ""}
        sides = (one_sided or {}).get(name)
        if sides is not None and all(sides.get(d) is not None for d in dofs):
            row["slope_change"] = slope_change(
                np.concatenate([np.asarray(sides[d][0], float) / sigma[d] for d in dofs]),
                np.concatenate([np.asarray(sides[d][1], float) / sigma[d] for d in dofs]))
        if name not in usable:
            row.update(standard_error=np.inf, standard_error_alone=np.inf, half_width_95=np.inf,
                       strongest_correlation=np.nan, correlated_with="", identifiable=False,
                       note="no sensitivity step moved it or a step failed")
            rows.append(row)
            continue
        j = usable.index(name)
        variance = np.inf if unseen[j] else float(C[j, j])
        se = float(np.sqrt(variance)) if np.isfinite(variance) and variance > 0 else np.inf
        alone = float(1.0 / np.sqrt(F[j, j])) if F[j, j] > 0 else np.inf
        corr, partner = np.nan, ""
        if p > 1:
            # of the estimates (C) when F is invertible; else minus the cosine of the whitened
            # effects (F), the same for two parameters, defined when they are exactly dependent
            M, sign = (C, 1.0) if np.isfinite(se) else (F, -1.0)
            scale = np.sqrt(np.clip(np.diag(M), 1e-300, None))
            R = sign * M[j] / (scale[j] * scale)
            R[j] = 0.0
            k = int(np.argmax(np.abs(R)))
            corr, partner = float(R[k]), usable[k]
        half = Z_95 * se
        row.update(standard_error=se, standard_error_alone=alone, half_width_95=half,
                   strongest_correlation=corr, correlated_with=partner,
                   identifiable=bool(half <= within_sd * float(prior_sd[name])),
                   note="its effect is a combination of the others' (or none)" if unseen[j] else "")
        if row["slope_change"] > max_slope_change:
            row["identifiable"] = False
            row["note"] = "; ".join(filter(None, [row["note"], (
                f"its -1 sd and +1 sd runs disagree (slope change {row['slope_change']:.2f} > {max_slope_change}): "
                "not linear over +-1 sd (a bundle going slack, or another equilibrium branch), so the "
                "half-width does not hold")]))
        rows.append(row)
    bounded = {name: side for name, side in (at_bound or {}).items() if name in names}
    by_name = {row["parameter"]: row for row in rows}
    for name, side in bounded.items():
        row = by_name[name]
        row["identifiable"] = False
        row["at_bound"] = side
        row["note"] = "; ".join(filter(None, [row["note"], f"at its {side} bound: the estimate is the bound, "
                                                           "not a minimum of the fit"]))
    # a bounded parameter without effect even alone: the others hold only if it stays there
    inert = [name for name in bounded
             if not Z_95 * by_name[name]["standard_error_alone"] <= within_sd * float(prior_sd[name])]
    if inert:
        for row in rows:
            if row["parameter"] not in bounded and row["identifiable"]:
                row["identifiable"] = False
                row["note"] = "; ".join(filter(None, [row["note"], f"conditional on {', '.join(inert)} (at a bound, "
                                                                   "no effect there): not shown identifiable"]))
    table = pd.DataFrame(rows)
    table.attrs["residual_sd"] = sigma
    table.attrs["conditional_on"] = inert
    table.attrs["fisher"] = (usable, F)
    return table


def identifiable_combinations(table: pd.DataFrame, max_slope_change: float = MAX_SLOPE_CHANGE) -> pd.DataFrame:
    """The parameter combinations the data identify (module docstring), from a
    :func:`parameter_identifiability` ``table`` and the Fisher information it was computed from
    (its ``attrs["fisher"]``). One row per eigen-direction, best determined first:
    ``combination`` (1, 2, ...), ``half_width_95_sd`` (in units of the parameters' sd),
    ``identifiable``, ``note``, and one column per usable parameter with its coefficient on
    theta_j / sd_j (unit norm; the largest coefficient positive)."""
    usable, fisher = table.attrs["fisher"]
    rows = table.set_index("parameter")
    columns = [*COMBINATION_META_COLUMNS, *usable]
    if not usable:
        return pd.DataFrame(columns=columns)
    within = float(rows["within_sd"].iloc[0])
    sd = np.array([float(rows.loc[q, "prior_sd"]) for q in usable])
    values, vectors = np.linalg.eigh(fisher * np.outer(sd, sd))
    unreliable = {q: ("at its bound" if rows.loc[q, "at_bound"] else "not linear over +-1 sd")
                  for q in usable if rows.loc[q, "at_bound"] or rows.loc[q, "slope_change"] > max_slope_change}
    conditional = list(table.attrs.get("conditional_on", []))
    out = []
    for k in np.argsort(-values):
        v = vectors[:, k] * np.sign(vectors[np.argmax(np.abs(vectors[:, k])), k])
        half = float(Z_95 / np.sqrt(values[k])) if values[k] > 1e-12 * max(values.max(), 1e-300) else np.inf
        weighed = [f"{q} ({why})" for q, why in unreliable.items() if abs(v[usable.index(q)]) >= COMBINATION_WEIGHT]
        notes = []
        if weighed:
            notes.append(f"weighs {', '.join(weighed)}")
        if conditional:
            notes.append(f"conditional on {', '.join(conditional)} (at a bound, no effect there)")
        out.append({"combination": len(out) + 1, "half_width_95_sd": half,
                    "identifiable": bool(half <= within and not notes), "note": "; ".join(notes),
                    **{q: float(c) for q, c in zip(usable, v)}})
    return pd.DataFrame(out, columns=columns)
