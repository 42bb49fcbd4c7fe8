"""Rule knee_passive_flexion: quasi-static passive flexion of the knee (thin wrapper of kneeflow.knee.stage)."""
from kneeflow.knee.stage import run_simulation
from kneeflow.snakemake_support import run_rule


def main():
    run_simulation(snakemake.input.osim, snakemake.params.out, "passive-flexion",
                   config_section=dict(snakemake.params.section),
                   max_flexion_deg=float(snakemake.params.max_flexion_deg))


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
