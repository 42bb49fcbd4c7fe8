"""Rule demo_trials: the demo subject's motion trials and its generic musculoskeletal model."""
from pathlib import Path

from kneeflow.demo.trials import generate_demo_trials
from kneeflow.ms.generic_model import write_osim
from kneeflow.snakemake_support import run_rule


def main():
    demo = snakemake.params.demo
    # the trials are of a subject of the demo's size; the model is the generic template (1.75 m,
    # 75 kg) that the musculoskeletal stage scales from the static trial
    generate_demo_trials(Path(snakemake.output.trials[0]).parent, seed=int(demo.get("seed", 0)),
                         mass_kg=float(snakemake.params.mass_kg), height_m=float(snakemake.params.height_m))
    write_osim(None, snakemake.output.model)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
