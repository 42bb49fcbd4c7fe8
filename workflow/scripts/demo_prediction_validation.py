"""Rule demo_prediction_validation: the demo lunge prediction against the truth (thin wrapper of
kneeflow.predict.validation.write_prediction_validation and kneeflow.predict.figures.kinematics_figure)."""
from kneeflow.figures import read_result_table
from kneeflow.predict.figures import kinematics_figure
from kneeflow.predict.validation import write_prediction_validation
from kneeflow.snakemake_support import run_rule


def main():
    i = snakemake.input
    p = snakemake.params
    write_prediction_validation(i.kinematics, i.forces, i.truth_kinematics, i.truth_forces, snakemake.output.summary,
                                translation_mm=float(p.translation_mm), rotation_deg=float(p.rotation_deg),
                                contact_of_peak=float(p.contact_of_peak))
    kinematics_figure(read_result_table(i.kinematics, "prediction kinematics"), snakemake.output.figure,
                      truth=read_result_table(i.truth_kinematics, "truth kinematics"),
                      title="Demo lunge: predicted secondary TF kinematics against the hidden truth")


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
