"""Rule demo_prediction_validation: the demo lunge prediction against the truth (thin wrapper of
kneeflow.predict.validation.write_prediction_validation)."""
from kneeflow.predict.validation import write_prediction_validation
from kneeflow.snakemake_support import run_rule


def main():
    i = snakemake.input
    write_prediction_validation(i.kinematics, i.forces, i.truth_kinematics, i.truth_forces, snakemake.output[0])


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
