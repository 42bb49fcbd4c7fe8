"""Rule ms_figures: a musculoskeletal trial's reviewer figure (thin wrapper of
kneeflow.ms.figures.write_trial_overview)."""
from pathlib import Path

from kneeflow.ms.figures import write_trial_overview
from kneeflow.snakemake_support import run_rule


def main():
    write_trial_overview(Path(snakemake.input.ik).parent, snakemake.output[0], side=snakemake.params.side,
                         title=snakemake.params.title)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
