"""Rule calibration_design: one chunk of the calibration's design of experiments (thin wrapper of
kneeflow.calibrate.stage.run_design_chunk), single-threaded."""
import os

from kneeflow.calibrate.stage import run_design_chunk
from kneeflow.snakemake_support import run_rule


def main():
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = "1"
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    section = dict(snakemake.params.section)
    run_design_chunk(snakemake.input.knee, snakemake.input.trial, snakemake.params.loads, snakemake.output[0],
                     int(snakemake.wildcards.chunk), int(snakemake.params.chunks), section)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
