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
    or ``error`` (the failure's message), ``phase`` ("design" or "refinement"), wall time (s)."""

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
