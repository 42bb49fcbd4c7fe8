"""Rule calibrate: knee-extension calibration of ligament properties (thin wrapper of
kneeflow.calibrate.stage): the refinement, sensitivity and calibration space after the
design jobs (rule calibration_design). The rule's threads are the design's worker processes, each
single-threaded (BLAS too), so --cores N keeps N cores busy without oversubscription."""
import os

from kneeflow.calibrate.stage import run_calibration
from kneeflow.snakemake_support import run_rule


def main():
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = "1"
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    section = dict(snakemake.params.section)
    section["workers"] = int(snakemake.threads)
    # the design was evaluated by the calibration_design jobs; refinement and the rest run here
    run_calibration(snakemake.input.knee, snakemake.input.trial, snakemake.params.loads, snakemake.params.out,
                    section, design_chunks=list(snakemake.input.design))


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
