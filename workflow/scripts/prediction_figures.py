"""Rule prediction_figures: the prediction's reviewer figures (thin wrapper of
kneeflow.predict.figures.write_prediction_figures)."""
from pathlib import Path

from kneeflow.predict.figures import write_prediction_figures
from kneeflow.snakemake_support import run_rule


def main():
    write_prediction_figures(Path(snakemake.input.pid).parent, Path(snakemake.output.tracking).parent,
                             trial=snakemake.params.trial)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
