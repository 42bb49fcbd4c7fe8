"""Rule knee_assemble: a knee .osim from the segmentation (thin wrapper of kneeflow.knee.assemble.run_assemble)."""
from kneeflow.knee.assemble import run_assemble
from kneeflow.snakemake_support import run_rule


def main():
    run_assemble(snakemake.params.meshes, snakemake.input.landmarks, snakemake.params.out,
                 side=snakemake.params.side, config_section=dict(snakemake.params.section))


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
