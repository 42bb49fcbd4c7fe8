"""Glue for ``workflow/scripts/*``: logging to the rule's log file, one-line errors, BLAS threads."""

from __future__ import annotations

import logging
import os
import sys
from typing import Callable

from . import BLAS_THREAD_VARIABLES
from .errors import InputError


def run_rule(snakemake, body: Callable[[], object], blas_threads: int | None = None) -> None:
    """Run ``body`` with logging into ``snakemake.log[0]`` and BLAS threads = rule threads, or
    ``blas_threads`` (1: rules whose threads are worker processes or threads of their own, and
    whose numbers must not depend on the thread count: multithreaded BLAS changes last digits).

    An :class:`InputError` is written as one line to the log and to stderr and the job fails,
    so Snakemake removes its outputs (nothing partial stays looking complete).
    """
    from threadpoolctl import threadpool_limits

    threads = str(blas_threads if blas_threads is not None else getattr(snakemake, "threads", 1))
    for variable in BLAS_THREAD_VARIABLES:
        os.environ[variable] = threads
    threadpool_limits(int(threads))
    log_path = snakemake.log[0] if len(snakemake.log) else None
    handlers = [logging.StreamHandler(sys.stderr)]
    if log_path:
        os.makedirs(os.path.dirname(log_path) or ".", exist_ok=True)
        handlers.append(logging.FileHandler(log_path, mode="w"))
    logging.basicConfig(level=logging.INFO, handlers=handlers, force=True,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        body()
    except InputError as error:
        logging.getLogger("kneeflow").error("kneeflow: error: %s", error)
        sys.exit(f"kneeflow: error: {error}")
