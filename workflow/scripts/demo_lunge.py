"""Rule demo_lunge: the demo's measured lunge knee kinematics from the truth knee (thin wrapper of
kneeflow.demo.lunge.generate_lunge)."""
from pathlib import Path

from kneeflow.demo.lunge import generate_lunge
from kneeflow.snakemake_support import run_rule


def main():
    out = snakemake.output
    generate_lunge(snakemake.input.knee, Path(snakemake.input.ik).parent, snakemake.input.coupling, out.measured,
                   out.truth, out.forces, out.summary, seed=int(snakemake.params.demo.get("seed", 0)),
                   time_step_s=float(snakemake.params.time_step_s), min_flexion_deg=float(snakemake.params.min_flexion_deg))


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
