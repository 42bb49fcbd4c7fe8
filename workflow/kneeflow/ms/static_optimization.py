"""Static optimisation: one OSQP quadratic programme per frame, warm-started, fixed sparsity.

For each frame i the muscle activations a (m,) and reserve controls e (k,) solve

    minimise    sum_m w_m a_m^2 + sum_c w_R,c e_c^2
    subject to  sum_m r_mc (a_m G_m + P_m) + R_c e_c = tau_c     for the selected coordinates c
                lb_m <= a_m <= ub_m   (default 0 <= a <= 1),   e_lo <= e_c <= e_hi

with r the moment arms (OpenSim's sign: r = -dl/dq, so r F is the generalised force), G the
rigid-tendon active gain and P the passive force of each muscle (N, along the tendon;
:func:`kneeflow.ms.muscle_model.force_coefficients`), tau the net generalised forces from inverse
dynamics and R_c the optimal force of the reserve actuator of coordinate c (its generalised force
is R_c e_c, N m or N). This is OpenSim's ``StaticOptimization`` with ``use_muscle_physiology`` and
activation exponent 2, its reserve ``CoordinateActuator``s penalised like muscles (weight 1).
OpenSim keeps the model's other forces in these equations: pass ``tau`` minus their generalised
forces (``coordinate_spring_forces`` for ``SpringGeneralizedForce`` springs/dampers).
Volume weighting (COMAK, Lenhart/Smith et al.): w_m proportional to the muscle volume
V_m = F_max l_opt / sigma, normalised to mean 1 so the scale of the reserve weight is unchanged.

The QP is built once (OSQP, Stellato et al. 2020) over the union sparsity pattern of the moment
arms over all frames, with explicit zeros where a moment arm vanishes in a frame, so that each
frame only calls ``update(l=, u=, Ax=)`` (q = 0 throughout) and re-solves warm-started from the
previous frame's primal and dual solution; polishing is on, so at convergence the active set is
solved exactly (agreement with an exact QP solve ~1e-8 for eps 1e-7).

Frames are reported, never silently wrong: ``status`` holds OSQP's status per frame, frames that
are not solved (infeasible demand without reserves, iteration limit) get NaN activations and
``ok`` False, and ``flagged`` marks frames in which an activation reached its upper bound or a
reserve exceeded ``reserve_threshold`` (N m).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import InputError

__all__ = ["SOResult", "solve_static_optimization", "volume_weights", "coordinate_spring_forces"]


@dataclass
class SOResult:
    """Per-frame static-optimisation results (n frames, m muscles, c selected coordinates)."""
    activations: np.ndarray           # (n, m), NaN in frames that were not solved
    muscle_forces: np.ndarray         # (n, m) tendon force a G + P, N
    reserve_controls: np.ndarray      # (n, c) reserve control e (0 where a coordinate has none)
    reserve_forces: np.ndarray        # (n, c) reserve generalised force R e, N m (or N)
    residual: np.ndarray              # (n, c) achieved minus required generalised force
    objective: np.ndarray             # (n,)
    status: list                      # (n,) OSQP status strings
    status_val: np.ndarray            # (n,) OSQP status codes
    ok: np.ndarray                    # (n,) bool: solved and equilibrium residual within tolerance
    iterations: np.ndarray            # (n,) ADMM iterations
    polished: np.ndarray              # (n,) bool: OSQP polishing succeeded
    at_upper_bound: np.ndarray        # (n, m) bool: activation at its upper bound
    reserve_exceeded: np.ndarray      # (n, c) bool: |reserve force| > reserve_threshold
    solve_time: np.ndarray            # (n,) s, wall time of update + solve per frame
    coordinates: np.ndarray           # (c,) indices of the selected coordinates (input order)
    reserve_coordinates: np.ndarray   # indices (into the selected coordinates) having a reserve
    weights: np.ndarray               # (m,) activation weights used
    settings: dict = field(default_factory=dict)

    @property
    def flagged(self) -> np.ndarray:
        """(n,) bool: frames with an activation at its upper bound, a reserve above threshold, or
        no valid solution."""
        return self.at_upper_bound.any(axis=1) | self.reserve_exceeded.any(axis=1) | ~self.ok

    @property
    def flagged_frames(self) -> np.ndarray:
        return np.flatnonzero(self.flagged)

    @property
    def failed_frames(self) -> np.ndarray:
        return np.flatnonzero(~self.ok)

    def summary(self) -> dict:
        """Small JSON-able digest (for qc.json)."""
        st = self.solve_time
        return {
            "frames": int(len(self.ok)),
            "failed_frames": self.failed_frames.tolist(),
            "frames_at_activation_bound": np.flatnonzero(self.at_upper_bound.any(axis=1)).tolist(),
            "frames_reserve_above_threshold": np.flatnonzero(self.reserve_exceeded.any(axis=1)).tolist(),
            "max_abs_reserve": float(np.nanmax(np.abs(self.reserve_forces))) if self.reserve_forces.size else 0.0,
            "max_abs_residual": float(np.nanmax(np.abs(self.residual))) if np.isfinite(self.residual).any() else None,
            "iterations_mean": float(np.mean(self.iterations)) if len(self.iterations) else 0.0,
            "solve_time_mean_s": float(np.mean(st)) if len(st) else 0.0,
            "solve_time_max_s": float(np.max(st)) if len(st) else 0.0,
            "settings": dict(self.settings),
        }


def volume_weights(muscle_volumes) -> np.ndarray:
    """Activation weights proportional to muscle volume, normalised to mean 1."""
    v = np.asarray(muscle_volumes, float)
    return v / v.mean()


def coordinate_spring_forces(forces, coordinate_names, q, qdot, source=None):
    """Generalised forces (n, c) [N m or N] of the model's ``SpringGeneralizedForce`` elements on
    the coordinates ``coordinate_names`` at coordinates ``q`` and speeds ``qdot`` (n, c, same
    columns): ``-stiffness (q - rest_length) - viscosity qdot`` (OpenSim's
    ``SpringGeneralizedForce::computeForceMagnitude``).

    OpenSim's ``StaticOptimization`` applies every force of the model's force set that is not an
    optimised actuator (only the muscles' and reserves' forces are replaced by the optimisation
    variables), so these springs and dampers are part of its equilibrium equations: the
    muscles and reserves must supply ``tau_ID - spring``, with ``tau_ID`` from inverse dynamics
    without model forces. (Lenhart 2015's ``knee_flex_r`` damper, 0.1 N m s/rad, adds up to
    0.8 N m in gait.) ``forces`` is ``OsimModel.forces`` (name -> record with ``type`` and
    ``properties``); elements with ``appliesForce`` false, or on other coordinates, are skipped."""
    q = np.asarray(q, float)
    qd = np.asarray(qdot, float)
    names = list(coordinate_names)
    if q.ndim != 2 or q.shape[1] != len(names) or qd.shape != q.shape:
        raise InputError(source, "q/qdot", f"arrays (n_frames, {len(names)})", f"{q.shape}, {qd.shape}")
    out = np.zeros_like(q)
    records = forces.values() if hasattr(forces, "values") else forces
    for rec in records:
        if getattr(rec, "type", None) != "SpringGeneralizedForce":
            continue
        props = getattr(rec, "properties", {}) or {}
        if props.get("appliesForce", True) is False:
            continue
        coord = props.get("coordinate")
        if coord not in names:
            continue
        vals = []
        for key in ("stiffness", "rest_length", "viscosity"):
            v = props.get(key, 0.0)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not np.isfinite(v):
                raise InputError(source, f"SpringGeneralizedForce '{rec.name}'/{key}", "a finite number", repr(v))
            vals.append(float(v))
        k, rest, c = vals
        j = names.index(coord)
        out[:, j] += -k * (q[:, j] - rest) - c * qd[:, j]
    return out


def _as_array(x, name, shape, source, allow_nan=False):
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise InputError(source, name, f"an array of shape {shape}", str(a.shape))
    if not allow_nan and not np.all(np.isfinite(a)):
        raise InputError(source, name, "finite values", "NaN or inf")
    return a


def solve_static_optimization(moment_arms, active_gain, passive, tau_required, reserves=None, *,
                              muscle_weights=None, activation_bounds=None, volume_weighted=False,
                              muscle_volumes=None, reserve_weight=1.0,
                              reserve_bounds=(-np.inf, np.inf), coordinates=None,
                              reserve_threshold=1.0, bound_tol=1e-4, residual_tol=1e-4,
                              eps_abs=1e-7, eps_rel=1e-7, max_iter=20000, polish=True,
                              warm_start=True, osqp_settings=None, source=None) -> SOResult:
    """Solve static optimisation frame by frame (see the module docstring for the problem).

    Parameters
    ----------
    moment_arms : (n, m, C) moment arms r = -dl/dq [m, or dimensionless for translations]
    active_gain, passive : (n, m) rigid-tendon active gain G and passive force P [N]
    tau_required : (n, C) net generalised forces from inverse dynamics [N m or N]
    reserves : (C,) reserve optimal forces R_c, or None for no reserves; entries <= 0 or NaN mean
        "no reserve on this coordinate"
    muscle_weights : (m,) extra positive activation weights (multiplied with volume weights)
    activation_bounds : (m, 2) or (2,) [lower, upper]; default [0, 1]
    volume_weighted, muscle_volumes : weight a_m^2 by V_m / mean(V) (V (m,) required)
    reserve_weight : scalar or (C,) weight of e_c^2
    reserve_bounds : (lower, upper) bounds of the reserve controls
    coordinates : indices (or boolean mask) of the C coordinates to enforce; default all
    reserve_threshold : |R e| above this [N m] flags the frame
    bound_tol : activation within this of its upper bound counts as "at the bound"
    residual_tol : a solved frame whose equilibrium residual exceeds this [N m] is not ``ok``
    eps_abs, eps_rel, max_iter, polish, warm_start : OSQP settings
    osqp_settings : further OSQP settings (dict), e.g. ``{"check_termination": 10}``
    source : file name used in error messages
    """
    import osqp

    r_all = np.asarray(moment_arms, dtype=float)
    if r_all.ndim != 3:
        raise InputError(source, "moment_arms", "an array (n_frames, n_muscles, n_coordinates)", str(r_all.shape))
    n, m, C = r_all.shape
    if not np.all(np.isfinite(r_all)):
        raise InputError(source, "moment_arms", "finite values", "NaN or inf")
    G = _as_array(active_gain, "active_gain", (n, m), source)
    P = _as_array(passive, "passive", (n, m), source)
    tau = _as_array(tau_required, "tau_required", (n, C), source)
    if np.any(G < 0):
        raise InputError(source, "active_gain", "non-negative gains (N)", f"min {G.min():g}")

    if coordinates is None:
        sel = np.arange(C)
    else:
        sel = np.asarray(coordinates)
        if sel.dtype == bool:
            if sel.shape != (C,):
                raise InputError(source, "coordinates", f"a boolean mask of length {C}", str(sel.shape))
            sel = np.flatnonzero(sel)
        else:
            sel = sel.astype(int).reshape(-1)
            if np.any((sel < 0) | (sel >= C)) or len(np.unique(sel)) != len(sel):
                raise InputError(source, "coordinates", f"distinct indices in [0, {C})", str(sel.tolist()))
    c = len(sel)

    # weights
    w = np.ones(m)
    if muscle_weights is not None:
        mw = _as_array(muscle_weights, "muscle_weights", (m,), source)
        if np.any(mw <= 0):
            raise InputError(source, "muscle_weights", "positive weights", f"min {mw.min():g}")
        w = w * mw
    if volume_weighted:
        if muscle_volumes is None:
            raise InputError(source, "muscle_volumes", "muscle volumes (m,) when volume_weighted", "None")
        vol = _as_array(muscle_volumes, "muscle_volumes", (m,), source)
        if np.any(vol <= 0):
            raise InputError(source, "muscle_volumes", "positive volumes", f"min {vol.min():g}")
        w = w * volume_weights(vol)

    # activation bounds
    if activation_bounds is None:
        lb, ub = np.zeros(m), np.ones(m)
    else:
        ab = np.asarray(activation_bounds, dtype=float)
        if ab.shape == (2,):
            ab = np.tile(ab, (m, 1))
        if ab.shape != (m, 2) or np.any(np.isnan(ab)):
            raise InputError(source, "activation_bounds", f"an array (m, 2) = ({m}, 2) or (2,)", str(ab.shape))
        lb, ub = ab[:, 0].copy(), ab[:, 1].copy()
        if np.any(lb > ub):
            raise InputError(source, "activation_bounds", "lower <= upper", "a lower bound above its upper")

    # reserves (on the selected coordinates)
    if reserves is None:
        R_sel = np.zeros(c)
    else:
        R = np.asarray(reserves, dtype=float).reshape(-1)
        if R.shape != (C,):
            raise InputError(source, "reserves", f"optimal forces (n_coordinates,) = ({C},)", str(R.shape))
        R = np.where(np.isnan(R), 0.0, R)
        if np.any(R < 0) or not np.all(np.isfinite(R)):
            raise InputError(source, "reserves", "finite optimal forces >= 0", str(R.tolist()))
        R_sel = R[sel]
    res_idx = np.flatnonzero(R_sel > 0)             # selected-coordinate rows having a reserve
    k = len(res_idx)
    rw = np.asarray(reserve_weight, dtype=float)
    if rw.ndim == 0:
        rw_sel = np.full(c, float(rw))
    elif rw.shape == (C,):
        rw_sel = rw[sel]
    else:
        raise InputError(source, "reserve_weight", f"a scalar or an array ({C},)", str(rw.shape))
    if k and (np.any(rw_sel[res_idx] <= 0) or not np.all(np.isfinite(rw_sel[res_idx]))):
        raise InputError(source, "reserve_weight", "positive finite weights", str(rw_sel.tolist()))
    rlo, rhi = (float(v) for v in reserve_bounds)
    if not rlo <= rhi:
        raise InputError(source, "reserve_bounds", "lower <= upper", f"({rlo:g}, {rhi:g})")

    # --- per-frame data: M (n, c, m) = r^T G, b (n, c) = tau - r^T P
    r_sel = r_all[:, :, sel]                                    # (n, m, c)
    M_all = np.transpose(r_sel, (0, 2, 1)) * G[:, None, :]       # (n, c, m)
    b_all = tau[:, sel] - np.einsum("nmc,nm->nc", r_sel, P)

    # --- fixed sparsity: union over frames of nonzero moment arms
    pattern = np.any(r_sel != 0.0, axis=0).T                    # (c, m)
    eq_rows, eq_cols = np.nonzero(pattern)
    ne = len(eq_rows)
    nv = m + k
    rows = np.concatenate([eq_rows, c + np.arange(m), res_idx, c + m + np.arange(k)])
    cols = np.concatenate([eq_cols, np.arange(m), m + np.arange(k), m + np.arange(k)])
    ids = np.arange(len(rows))
    A_ids = sp.coo_matrix((ids + 1.0, (rows, cols)), shape=(c + nv, nv)).tocsc()
    A_ids.sort_indices()
    perm = A_ids.data.astype(np.int64) - 1                      # data slot -> entry id
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    eq_pos = inv[:ne]                                           # data slots of the equality entries
    entry_vals = np.concatenate([np.zeros(ne), np.ones(m), R_sel[res_idx], np.ones(k)])
    # representative magnitudes for OSQP's scaling (mean |coefficient| over frames)
    rep = np.abs(M_all[:, eq_rows, eq_cols]).mean(axis=0) if n else np.ones(ne)
    entry_vals[:ne] = np.where(rep > 0, rep, 1.0)
    A0 = sp.csc_matrix((entry_vals[perm], A_ids.indices.copy(), A_ids.indptr.copy()), shape=(c + nv, nv))
    data = A0.data.copy()

    Pdiag = 2.0 * np.concatenate([w, rw_sel[res_idx]])
    Pm = sp.csc_matrix(sp.diags(Pdiag))
    q = np.zeros(nv)
    lo_fixed = np.concatenate([lb, np.full(k, rlo)])
    hi_fixed = np.concatenate([ub, np.full(k, rhi)])
    b0 = b_all[0] if n else np.zeros(c)
    settings = dict(eps_abs=float(eps_abs), eps_rel=float(eps_rel), max_iter=int(max_iter),
                    polishing=bool(polish), warm_starting=bool(warm_start), verbose=False,
                    polish_refine_iter=10)
    if osqp_settings:
        settings.update(osqp_settings)
    prob = osqp.OSQP()
    prob.setup(Pm, q, A0, np.concatenate([b0, lo_fixed]), np.concatenate([b0, hi_fixed]), **settings)

    act = np.full((n, m), np.nan)
    ctrl = np.zeros((n, c))
    status, status_val = [], np.zeros(n, dtype=int)
    iters = np.zeros(n, dtype=int)
    polished = np.zeros(n, dtype=bool)
    objective = np.full(n, np.nan)
    times = np.zeros(n)
    solved_codes = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
    last_x = last_y = None
    for i in range(n):
        t0 = time.perf_counter()
        data[eq_pos] = M_all[i, eq_rows, eq_cols]
        bi = b_all[i]
        prob.update(l=np.concatenate([bi, lo_fixed]), u=np.concatenate([bi, hi_fixed]), Ax=data)
        if warm_start and last_x is not None:
            prob.warm_start(x=last_x, y=last_y)
        res = prob.solve(raise_error=False)
        times[i] = time.perf_counter() - t0
        info = res.info
        status.append(str(info.status))
        status_val[i] = int(info.status_val)
        iters[i] = int(info.iter)
        polished[i] = int(info.status_polish) == 1
        if info.status_val in solved_codes and res.x is not None and np.all(np.isfinite(res.x)):
            x = np.array(res.x, dtype=float)
            act[i] = x[:m]
            ctrl[i, res_idx] = x[m:]
            objective[i] = float(np.sum(w * x[:m] ** 2) + np.sum(rw_sel[res_idx] * x[m:] ** 2))
            last_x, last_y = x, np.array(res.y, dtype=float)
        else:
            ctrl[i] = np.nan
    forces = act * G + P
    reserve_forces = ctrl * R_sel[None, :]
    achieved = np.einsum("nmc,nm->nc", r_sel, forces) + reserve_forces
    residual = achieved - tau[:, sel]
    solved = np.isin(status_val, [int(s) for s in solved_codes[:1]])
    ok = solved & np.all(np.abs(residual) <= residual_tol, axis=1)
    at_ub = (act >= ub[None, :] - bound_tol) & np.isfinite(act)
    res_exc = np.abs(np.nan_to_num(reserve_forces)) > reserve_threshold
    settings_out = dict(settings)
    settings_out.update(volume_weighted=bool(volume_weighted), reserve_threshold=float(reserve_threshold),
                        bound_tol=float(bound_tol), residual_tol=float(residual_tol),
                        reserve_bounds=[rlo, rhi])
    return SOResult(activations=act, muscle_forces=forces, reserve_controls=ctrl,
                    reserve_forces=reserve_forces, residual=residual, objective=objective,
                    status=status, status_val=status_val, ok=ok, iterations=iters, polished=polished,
                    at_upper_bound=at_ub, reserve_exceeded=res_exc, solve_time=times,
                    coordinates=sel, reserve_coordinates=res_idx, weights=w, settings=settings_out)
