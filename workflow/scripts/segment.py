"""Rule segment: stage 1 on one subject (thin wrapper of kneeflow.segment.stage.run_segment)."""
from kneeflow.segment.stage import run_segment
from kneeflow.snakemake_support import run_rule


def main():
    inputs = snakemake.input
    cad = {name: inputs.get(f"cad_{name}") for name in
           ("femoral_component", "tibial_tray", "tibial_insert", "patellar_component")}
    run_segment(inputs.image, snakemake.params.out, labels_path=inputs.get("labels"),
                label_table_path=inputs.get("label_table"), cad_paths=cad,
                reference_dir=snakemake.params.reference, config_section=dict(snakemake.params.segment),
                side=snakemake.params.side)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
