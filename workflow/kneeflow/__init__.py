"""kneeflow: a reproducible, subject-specific knee-mechanics workflow.

Stages (each a subpackage with a plain-function core and a thin CLI):
``demo`` (synthetic subject), ``imaging`` (volumes, phantom CT), ``segment``
(segmentation, meshing, implant placement, landmarks), ``ms`` (musculoskeletal static
optimisation), ``knee`` (the knee model: ligaments, contact, equilibrium), ``calibrate``
(ligament calibration by design of experiments), ``predict`` (the load-controlled prediction).

Importing kneeflow sets ``NPY_DISABLE_CPU_FEATURES`` (unless already set) to
:data:`PORTABLE_NUMPY_DISPATCH`, so that a numpy loaded after it, and every process started
from it (the workflow's jobs, the calibration's worker pool), gives the same numbers on every
x86-64 machine with AVX2. Why: numpy's AVX-512 kernels (exp, log, sin, ... and some
reductions) round differently in the last digit from its AVX2 ones, and the finite-element
knee's internal rotation under light load is ill-conditioned enough to turn such differences
into a different calibration: on an AVX-512 machine the demo design's objectives moved by up to
0.22 (of 1.1-1.9) and the calibration ended at 0.989 instead of 0.627. Only numpy's own
run-time dispatch is concerned (its baseline, OpenBLAS and numba gave identical numbers).

It also gives BLAS one thread (``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` and
``MKL_NUM_THREADS`` = 1) unless one of them is already set, so that the CLI, the Python API and
the workflow give the same numbers on any number of cores. Why: multithreaded OpenBLAS changes
last digits, and the knee's equilibrium amplifies them (measured on 2 cores: the demo lunge's
tuned flexion RMS 0.0396684 deg with 2 BLAS threads against the workflow's 0.0396608 with 1).
The workflow's rules set their own count (``snakemake_support.run_rule``).
"""

import os as _os
import sys as _sys

#: numpy's (>= 2.3) run-time dispatch targets switched off: those needing AVX-512; the AVX2 and
#: FMA3 target (``X86_V3``) stays. Names numpy does not know are ignored (an ImportWarning).
PORTABLE_NUMPY_DISPATCH = "X86_V4 AVX512_ICL AVX512_SPR"
_os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", PORTABLE_NUMPY_DISPATCH)

#: the variables BLAS libraries read for their thread count (OpenBLAS reads the first it finds)
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
if not any(_os.environ.get(_variable) for _variable in BLAS_THREAD_VARIABLES):
    for _variable in BLAS_THREAD_VARIABLES:
        _os.environ[_variable] = "1"
    if "numpy" in _sys.modules:                 # BLAS already loaded: the variables come too late
        from threadpoolctl import threadpool_limits as _threadpool_limits

        _threadpool_limits(1, user_api="blas")

__version__ = "0.1.0"
