"""Rule demo_subject: generate resources/demo/ (thin wrapper of kneeflow.demo.generate)."""
from pathlib import Path

from kneeflow.demo.generate import generate_demo_subject
from kneeflow.snakemake_support import run_rule


def main():
    demo = snakemake.params.demo
    generate_demo_subject(Path(snakemake.output.ct).parent, seed=int(demo.get("seed", 0)),
                          spacing_m=float(demo.get("spacing_mm", 0.5)) * 1e-3,
                          noise_hu=float(demo.get("noise_hu", 20.0)),
                          psf_sigma_m=float(demo.get("psf_sigma_mm", 0.4)) * 1e-3)


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
