"""Rule demo_calibration_validation: the calibration's recovery of the demo's hidden truth (thin
wrapper of kneeflow.calibrate.recovery.write_recovery)."""
from kneeflow.calibrate.recovery import write_recovery
from kneeflow.snakemake_support import run_rule


def main():
    write_recovery(snakemake.input.calibrated, snakemake.input.sensitivity,
                   snakemake.input.identifiability, snakemake.input.truth,
                   snakemake.output[0], tolerance=float(snakemake.params.tolerance),
                   combinations_csv=snakemake.input.combinations)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
