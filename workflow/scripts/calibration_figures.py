"""Rule calibration_figures: the calibration's reviewer figures (thin wrapper of
kneeflow.calibrate.figures.write_calibration_figures)."""
from pathlib import Path

from kneeflow.calibrate.figures import write_calibration_figures
from kneeflow.snakemake_support import run_rule


def main():
    write_calibration_figures(Path(snakemake.input.doe).parent, Path(snakemake.output.space).parent,
                              subject=snakemake.params.subject)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
