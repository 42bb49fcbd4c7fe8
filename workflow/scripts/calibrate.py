"""Rule calibrate: knee-extension calibration of ligament properties (thin wrapper of
kneeflow.calibrate.stage): the refinement, sensitivity and calibration space after the
design jobs (rule calibration_design). The rule's threads are the design's worker processes, each
single-threaded (BLAS too), so --cores N keeps N cores busy without oversubscription."""
from kneeflow.calibrate.stage import run_calibration
from kneeflow.snakemake_support import run_rule


def main():
    section = dict(snakemake.params.section)
    section["workers"] = int(snakemake.threads)
    # the design was evaluated by the calibration_design jobs; refinement and the rest run here
    run_calibration(snakemake.input.knee, snakemake.input.trial, snakemake.params.loads, snakemake.params.out,
                    section, design_chunks=list(snakemake.input.design))


run_rule(snakemake, main, blas_threads=1)  # noqa: F821 (snakemake is injected by the script directive)
