"""Rule demo_prediction_validation: the demo lunge prediction against the truth (thin wrapper of
kneeflow.predict.validation.write_prediction_validation)."""
from kneeflow.predict.validation import write_prediction_validation
from kneeflow.snakemake_support import run_rule


def main():
    i = snakemake.input
    p = snakemake.params
    write_prediction_validation(i.kinematics, i.forces, i.truth_kinematics, i.truth_forces, snakemake.output[0],
                                translation_mm=float(p.translation_mm), rotation_deg=float(p.rotation_deg),
                                contact_of_peak=float(p.contact_of_peak))


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
