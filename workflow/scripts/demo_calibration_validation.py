"""Rule demo_calibration_validation: the calibration's recovery of the demo's hidden truth (thin
wrapper of kneeflow.calibrate.recovery.write_recovery and kneeflow.calibrate.figures.recovery_figure)."""
from kneeflow.calibrate.figures import recovery_figure
from kneeflow.calibrate.recovery import write_recovery
from kneeflow.snakemake_support import run_rule


def main():
    summary = write_recovery(snakemake.input.calibrated, snakemake.input.sensitivity,
                             snakemake.input.identifiability, snakemake.input.truth,
                             snakemake.output.summary, tolerance=float(snakemake.params.tolerance),
                             combinations_csv=snakemake.input.combinations)
    recovery_figure(summary, snakemake.output.figure,
                    title="Demo: recovery of the hidden ligament properties (calibrated ±95 % half-width)")


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
