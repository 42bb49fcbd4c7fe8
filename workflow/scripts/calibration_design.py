"""Rule calibration_design: one chunk of the calibration's design of experiments (thin wrapper of
kneeflow.calibrate.stage.run_design_chunk), single-threaded."""
from kneeflow.calibrate.stage import run_design_chunk
from kneeflow.snakemake_support import run_rule


def main():
    section = dict(snakemake.params.section)
    run_design_chunk(snakemake.input.knee, snakemake.input.trial, snakemake.params.loads, snakemake.output[0],
                     int(snakemake.wildcards.chunk), int(snakemake.params.chunks), section)


run_rule(snakemake, main, blas_threads=1)  # noqa: F821 (snakemake is injected by the script directive)
