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
* :func:`polish`: Levenberg-Marquardt (Marquardt 1963; forward-difference Jacobian of the
  weighted kinematic residuals, scaled by the parameters' sd, a trust region of 1 sd per step)
  from several distinct good points (:func:`distinct_best`): the search ends at a local minimum,
  the lowest of those reached, not wherever the surrogate's last evaluation happened to be.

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


class InitialModelFailed(DesignFailed):
    """The knee with its own (nominal) properties does not simulate the trial: the loads, posture
    or contact settings are the likely cause, and every design point would fail the same way."""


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
#: the polish's starts lie at least this far apart (Euclidean, in sd of each parameter)
POLISH_SEPARATION_SD = 3.0
#: the polish moves no parameter by more than this per step (sd): the objective curves at that scale
POLISH_MAX_STEP_SD = 1.0


@dataclass
class _Descent:
    """One Levenberg-Marquardt descent of :func:`polish`: its current point, damping and Jacobian."""

    current: Evaluation
    damping: float = 1e-3
    jacobian: np.ndarray | None = None
    done: bool = False


def distinct_best(evaluations: list[Evaluation], parameters: list[Parameter], count: int,
                  separation_sd: float = POLISH_SEPARATION_SD) -> list[dict]:
    """The values of up to ``count`` successful evaluations, best objective first, each at least
    ``separation_sd`` (Euclidean, in units of each parameter's sd) from those taken before: the
    starts of a multi-start polish, one per region of the design's good points."""
    names = [p.name for p in parameters]
    sd = np.array([p.sd for p in parameters])
    chosen: list[np.ndarray] = []
    starts: list[dict] = []
    for e in sorted((e for e in evaluations if e.ok), key=lambda e: float(e.result["objective"])):
        z = np.array([e.values[n] for n in names]) / sd
        if all(np.linalg.norm(z - c) >= separation_sd for c in chosen):
            chosen.append(z)
            starts.append(dict(e.values))
            if len(starts) == count:
                break
    return starts


def polish(function: Callable[[dict], dict], parameters: list[Parameter], starts: dict | list[dict], iterations: int,
           workers: int = 1, progress=None, pool: Executor | None = None) -> list[Evaluation]:
    """Levenberg-Marquardt on the residuals from each of ``starts`` (parameter values; one dict or
    a list): ``function(values)`` returns the objective and ``residuals``, the weighted residual
    vector whose squared norm the objective approximates (sum_d w_d RMS_d against
    sqrt(sum_d w_d^2 RMS_d^2)). One descent from each start, the lowest minimum wins (a
    multi-start: a single descent from the search's best point can end in a secondary minimum; on
    the demo the best design points lie in a basin at the bounds, objective 0.56, while a descent
    from a lower-ranked distinct point reaches 0.49 next to the truth). Each iteration: the Jacobian by
    forward differences of ``POLISH_STEP_SD`` sd per parameter (backwards at an upper bound; a
    failed column holds its parameter), then the steps at damping lambda and 10 lambda
    (Marquardt's diagonal scaling, in units of sd, at most ``POLISH_MAX_STEP_SD`` per parameter,
    clipped to the bounds); the better one is taken when it lowers the objective itself
    (lambda / 10), else lambda x 100 and the next iteration reuses the Jacobian. At most
    ``iterations`` steps; a descent stops early when a step would move no parameter by 0.01 sd.
    The points of all descents of an iteration are evaluated together (in parallel) and are the
    same whatever ``workers``. Returns every evaluation (phase "polish")."""
    names = [p.name for p in parameters]
    lower = np.array([p.lower for p in parameters])
    upper = np.array([p.upper for p in parameters])
    sd = np.array([p.sd for p in parameters])
    starts = [starts] if isinstance(starts, dict) else list(starts)
    new: list[Evaluation] = []
    most = len(starts) * (1 + iterations * (len(names) + 2))
    residuals: dict[int, np.ndarray] = {}           # kept out of the rows (doe.csv, logs): id -> vector

    def run(points):
        if not len(points):
            return []
        done = evaluate_points(function, parameters, np.atleast_2d(np.asarray(points, float)), "polish", workers,
                               pool=pool)
        for e in done:
            vector = e.result.pop("residuals", None)
            if vector is not None:
                residuals[id(e)] = np.asarray(vector, float)
            new.append(e)
            if progress:
                progress(e, len(new), most)
        return done

    def point(d: _Descent) -> np.ndarray:
        return np.array([d.current.values[n] for n in names])

    descents = [_Descent(e) for e in run([[s[n] for n in names] for s in starts]) if e.ok]
    for iteration in range(iterations):
        active = [d for d in descents if not d.done]
        if not active:
            break
        # the Jacobians the active descents need, evaluated together
        wanted = [d for d in active if d.jacobian is None]
        offsets = [np.where(point(d) + POLISH_STEP_SD * sd > upper, -1.0, 1.0) * POLISH_STEP_SD * sd for d in wanted]
        columns = run(np.vstack([point(d) + np.diag(h) for d, h in zip(wanted, offsets)])) if wanted else []
        for k, (d, h) in enumerate(zip(wanted, offsets)):
            r = residuals[id(d.current)]
            d.jacobian = np.zeros((len(r), len(names)))
            for j, e in enumerate(columns[k * len(names):(k + 1) * len(names)]):
                if e.ok:
                    d.jacobian[:, j] = (residuals[id(e)] - r) / h[j]
        # two damped steps per descent, evaluated together
        trial_points, stepping = [], []
        for d in active:
            x = point(d)
            r = residuals[id(d.current)]
            Js = d.jacobian * sd                                     # per sd of each parameter
            A, g = Js.T @ Js, Js.T @ r
            D = np.diag(np.maximum(np.diag(A), 1e-12 * max(np.diag(A).max(), 1e-30)))
            steps = []
            for lam in (d.damping, 10 * d.damping):
                dz = -np.linalg.solve(A + lam * D, g)
                dz *= min(1.0, POLISH_MAX_STEP_SD / max(np.max(np.abs(dz)), 1e-300))   # a trust region
                steps.append(np.clip(x + dz * sd, lower, upper))
            if max(np.max(np.abs(step - x) / sd) for step in steps) < 0.01:
                d.done = True
                continue
            trial_points += steps
            stepping.append(d)
        trials = run(np.array(trial_points)) if trial_points else []
        for k, d in enumerate(stepping):
            pair = trials[2 * k:2 * k + 2]
            better = [(float(e.result["objective"]), j, e) for j, e in enumerate(pair)
                      if e.ok and float(e.result["objective"]) < float(d.current.result["objective"])]
            if better:
                _, j, d.current = min(better, key=lambda t: t[0])
                d.damping = max((d.damping, 10 * d.damping)[j] / 10, 1e-9)
                d.jacobian = None
            else:
                d.damping *= 100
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
