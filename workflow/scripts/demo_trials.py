"""Rule demo_trials: the demo subject's motion trials and its generic musculoskeletal model."""
from pathlib import Path

from kneeflow.demo.trials import generate_demo_trials
from kneeflow.ms.generic_model import write_osim
from kneeflow.snakemake_support import run_rule


def main():
    demo = snakemake.params.demo
    generate_demo_trials(Path(snakemake.output.trials[0]).parent, seed=int(demo.get("seed", 0)))
    write_osim(None, snakemake.output.model)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
