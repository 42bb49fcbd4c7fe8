"""Design of experiments over the calibrated parameters, then Bayesian refinement.

* :func:`latin_hypercube`: a maximin Latin hypercube (scikit-optimize ``Lhs``, McKay et al. 1979;
  maximin criterion of Johnson et al. 1990) of ``n`` points within the parameters' bounds, seeded.
* :func:`evaluate_points`: each point one evaluation (a knee-extension simulation and its
  objective, passed in as a function), in a pool of ``workers`` processes; a point whose
  evaluation fails is recorded as failed with its message and the design goes on; more than
  ``max_failed_fraction`` failures stop with a summary.
* :func:`refine`: Gaussian-process surrogate with expected improvement (scikit-optimize
  ``Optimizer``; Jones et al. 1998), told every evaluation so far, asked for ``batch`` points at a
  time (constant-liar batching) until ``n_calls`` more evaluations.
* :func:`polish`: Levenberg-Marquardt from the best point (Marquardt 1963; forward-difference
  Jacobian of the weighted kinematic residuals, scaled by the parameters' sd): the search ends at
  a local minimum, not wherever the surrogate's last evaluation happened to be, so that the
  calibrated values do not hinge on the round-off of the evaluations before.

Rows (:class:`Evaluation`) carry the parameters, the objective, its parts (RMS per DOF), the wall
time and the status; :func:`doe_table` turns them into ``doe.csv``.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd

from .parameters import Parameter


@dataclass
class Evaluation:
    """One evaluated point: ``values`` {parameter name: value}, ``result`` (objective and parts)
    or ``error`` (the failure's message), ``phase`` ("design", "refinement" or "polish"), wall
    time (s)."""

    values: dict[str, float]
    phase: str
    result: dict = field(default_factory=dict)
    error: str | None = None
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None and np.isfinite(self.result.get("objective", np.nan))


class DesignFailed(RuntimeError):
    """Too many design points failed; the message summarises them."""


def latin_hypercube(parameters: list[Parameter], n: int, seed: int = 0, iterations: int = 1000) -> np.ndarray:
    """(n, p) maximin Latin hypercube in the parameters' bounds (scikit-optimize ``Lhs``)."""
    from skopt.sampler import Lhs
    from skopt.space import Space

    if n < 2:
        raise ValueError(f"a Latin hypercube needs at least 2 points, got {n}")
    space = Space([(p.lower, p.upper) for p in parameters])
    return np.asarray(Lhs(criterion="maximin", iterations=iterations).generate(space.dimensions, n,
                                                                               random_state=seed), float)


def timed_call(function, values):
    """``(function(values), None, wall s)``, or ``({}, "Error: message", wall s)`` if it raised."""
    start = time.perf_counter()
    try:
        return function(values), None, time.perf_counter() - start
    except Exception as exc:                             # a failed design point is data, not a crash
        return {}, f"{type(exc).__name__}: {exc}", time.perf_counter() - start


def evaluate_points(function: Callable[[dict], dict], parameters: list[Parameter], points: np.ndarray,
                    phase: str, workers: int = 1, progress: Callable[[Evaluation, int, int], None] | None = None,
                    pool: Executor | None = None) -> list[Evaluation]:
    """Evaluate ``function(values) -> {"objective": ..., ...}`` at each point (rows of ``points``),
    in ``workers`` processes or in ``pool`` (kept across calls, so that each worker process builds
    its knee once per calibration); ``function`` must then be picklable (a module-level function
    or a ``functools.partial`` of one)."""
    names = [p.name for p in parameters]
    todo = [dict(zip(names, map(float, row))) for row in np.atleast_2d(points)]
    out: list[Evaluation] = []
    if pool is not None or (workers > 1 and len(todo) > 1):
        owned = pool is None
        pool = pool or ProcessPoolExecutor(max_workers=workers)
        try:
            for values, (result, error, wall) in zip(todo, pool.map(timed_call, [function] * len(todo), todo)):
                out.append(Evaluation(values, phase, result, error, wall))
                if progress:
                    progress(out[-1], len(out), len(todo))
        finally:
            if owned:
                pool.shutdown()
    else:
        for values in todo:
            result, error, wall = timed_call(function, values)
            out.append(Evaluation(values, phase, result, error, wall))
            if progress:
                progress(out[-1], len(out), len(todo))
    return out


def check_failures(evaluations: list[Evaluation], max_failed_fraction: float) -> None:
    failed = [e for e in evaluations if not e.ok]
    if evaluations and len(failed) > max_failed_fraction * len(evaluations):
        messages = sorted({(e.error or "non-finite objective").split("\n")[0][:200] for e in failed})
        raise DesignFailed(f"{len(failed)} of {len(evaluations)} evaluations failed (more than "
                           f"{max_failed_fraction:.0%}): " + "; ".join(messages[:5]))


def refine(function: Callable[[dict], dict], parameters: list[Parameter], evaluations: list[Evaluation],
           n_calls: int, batch: int = 2, seed: int = 0, workers: int = 1, progress=None,
           pool: Executor | None = None) -> list[Evaluation]:
    """Bayesian refinement seeded with ``evaluations`` (their failures excluded): GP + EI,
    ``n_calls`` evaluations in batches of ``batch``. Returns the new evaluations."""
    from skopt import Optimizer

    names = [p.name for p in parameters]
    optimizer = Optimizer([(p.lower, p.upper) for p in parameters], base_estimator="GP", acq_func="EI",
                          n_initial_points=0, random_state=seed)
    good = [e for e in evaluations if e.ok]
    if good:
        optimizer.tell([[e.values[n] for n in names] for e in good], [float(e.result["objective"]) for e in good])
    new: list[Evaluation] = []
    while len(new) < n_calls:
        k = min(batch, n_calls - len(new))
        points = np.asarray(optimizer.ask(n_points=k), float) if k > 1 else np.asarray([optimizer.ask()], float)
        done = evaluate_points(function, parameters, points, "refinement", workers, pool=pool)
        for e in done:
            # a failed point is told a poor value (the worst seen) so that it is not asked again
            worst = max([float(x.result["objective"]) for x in good + new if x.ok] or [1e6])
            optimizer.tell([e.values[n] for n in names], float(e.result["objective"]) if e.ok else worst)
            new.append(e)
            if progress:
                progress(e, len(new), n_calls)
    return new


#: the polish's forward-difference step, in standard deviations of each parameter
POLISH_STEP_SD = 0.25


def polish(function: Callable[[dict], dict], parameters: list[Parameter], start: dict, iterations: int,
           workers: int = 1, progress=None, pool: Executor | None = None) -> list[Evaluation]:
    """Levenberg-Marquardt on the residuals from ``start`` (parameter values): ``function(values)``
    returns the objective and ``residuals``, the weighted residual vector whose squared norm the
    objective approximates (sum_d w_d RMS_d against sqrt(sum_d w_d^2 RMS_d^2)). Each iteration: the
    Jacobian by forward differences of ``POLISH_STEP_SD`` sd per parameter (backwards at an upper
    bound; a failed column holds its parameter), then the steps at damping lambda and 10 lambda
    (Marquardt's diagonal scaling, in units of sd, clipped to the bounds); the better one is taken
    when it lowers the objective itself (lambda / 10), else lambda x 100 and the next iteration
    reuses the Jacobian. At most ``iterations`` steps; stops early when a step would move no
    parameter by 0.01 sd. The same points whatever ``workers``. Returns every evaluation (phase
    "polish")."""
    names = [p.name for p in parameters]
    lower = np.array([p.lower for p in parameters])
    upper = np.array([p.upper for p in parameters])
    sd = np.array([p.sd for p in parameters])
    new: list[Evaluation] = []
    most = 1 + iterations * (len(names) + 2)

    residuals: dict[int, np.ndarray] = {}           # kept out of the rows (doe.csv, logs): id -> vector

    def run(points):
        done = evaluate_points(function, parameters, np.atleast_2d(points), "polish", workers, pool=pool)
        for e in done:
            vector = e.result.pop("residuals", None)
            if vector is not None:
                residuals[id(e)] = np.asarray(vector, float)
            new.append(e)
            if progress:
                progress(e, len(new), most)
        return done

    current = run(np.array([[start[n] for n in names]]))[0]
    if not current.ok:
        return new
    damping, jacobian = 1e-3, None
    for _ in range(iterations):
        x = np.array([current.values[n] for n in names])
        r = residuals[id(current)]
        if jacobian is None:
            h = np.where(x + POLISH_STEP_SD * sd > upper, -1.0, 1.0) * POLISH_STEP_SD * sd
            columns = run(x + np.diag(h))
            jacobian = np.zeros((len(r), len(names)))
            for j, e in enumerate(columns):
                if e.ok:
                    jacobian[:, j] = (residuals[id(e)] - r) / h[j]
        Js = jacobian * sd                                   # per sd of each parameter
        A, g = Js.T @ Js, Js.T @ r
        D = np.diag(np.maximum(np.diag(A), 1e-12 * max(np.diag(A).max(), 1e-30)))
        steps = []
        for lam in (damping, 10 * damping):
            dz = -np.linalg.solve(A + lam * D, g)
            steps.append(np.clip(x + dz * sd, lower, upper))
        if max(np.max(np.abs(s - x) / sd) for s in steps) < 0.01:
            break
        trials = run(np.array(steps))
        better = [(float(e.result["objective"]), k, e) for k, e in enumerate(trials)
                  if e.ok and float(e.result["objective"]) < float(current.result["objective"])]
        if better:
            _, k, current = min(better, key=lambda t: t[0])
            damping = max((damping, 10 * damping)[k] / 10, 1e-9)
            jacobian = None
        else:
            damping *= 100
    return new


def doe_table(evaluations: list[Evaluation]) -> pd.DataFrame:
    """One row per evaluation: index, phase, parameters, objective, its parts, wall time, status."""
    rows = []
    for k, e in enumerate(evaluations):
        row = {"evaluation": k, "phase": e.phase, **e.values}
        row.update({key: value for key, value in e.result.items() if np.isscalar(value)})
        row.update({"wall_s": e.wall_s, "status": "ok" if e.ok else "failed", "message": e.error or ""})
        rows.append(row)
    return pd.DataFrame(rows)


def best(evaluations: list[Evaluation]) -> Evaluation:
    good = [e for e in evaluations if e.ok]
    if not good:
        raise DesignFailed("no evaluation succeeded")
    return min(good, key=lambda e: float(e.result["objective"]))
