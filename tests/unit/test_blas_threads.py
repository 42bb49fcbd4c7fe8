"""kneeflow gives BLAS one thread (kneeflow/__init__) unless the user set a count, also when numpy
was imported first; provenance records the count. Multithreaded OpenBLAS changes last digits, so
the CLI and the Python API would otherwise differ from the workflow's rules on a multi-core machine."""
import json
import os
import subprocess
import sys

import kneeflow

PROBE = "import json, kneeflow; from kneeflow.provenance import blas_threads; print(json.dumps(blas_threads()))"
NUMPY_FIRST = "import numpy; " + PROBE


def _probe(code: str, **variables: str) -> dict:
    environment = {k: v for k, v in os.environ.items() if k not in kneeflow.BLAS_THREAD_VARIABLES}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**environment, **variables}, check=True)
    return json.loads(run.stdout)


def test_blas_gets_one_thread_when_the_user_set_none():
    found = _probe(PROBE)
    assert found and set(found.values()) == {1}, found


def test_blas_gets_one_thread_when_numpy_was_imported_first():
    found = _probe(NUMPY_FIRST)
    assert found and set(found.values()) == {1}, found


def test_a_count_the_user_set_is_kept():
    found = _probe(PROBE, OPENBLAS_NUM_THREADS="2")
    assert set(found.values()) == {2}, found
    found = _probe(PROBE, OMP_NUM_THREADS="2")        # any one of the variables counts as a choice
    assert set(found.values()) == {2}, found


def test_provenance_records_the_blas_threads():
    from kneeflow.provenance import provenance

    threads = provenance()["blas_threads"]
    assert threads and all(isinstance(n, int) and n >= 1 for n in threads.values())
