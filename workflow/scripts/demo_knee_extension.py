"""Rule demo_knee_extension: the demo's measured knee-extension kinematics (thin wrapper of
kneeflow.demo.knee_extension.generate_knee_extension). The rule's threads build the truth knee's
distance grids (kneeflow.geometry.build_threads); BLAS stays single-threaded, so the truth is the
same number for number whatever the threads (multithreaded BLAS changes its last digits)."""
from kneeflow.demo.knee_extension import MAX_FLEXION_DEG, generate_knee_extension
from kneeflow.geometry import build_threads
from kneeflow.snakemake_support import run_rule


def main():
    demo = snakemake.params.demo
    out = snakemake.output
    with build_threads(int(snakemake.threads)):
        generate_knee_extension(snakemake.input.knee, snakemake.input.truth_motion, out.measured, out.truth,
                                out.properties, seed=int(demo.get("seed", 0)),
                                step_deg=float(demo.get("knee_extension_step_deg", 5.0)),
                                max_flexion_deg=float(demo.get("knee_extension_max_flexion_deg", MAX_FLEXION_DEG)))


run_rule(snakemake, main, blas_threads=1)  # noqa: F821 (snakemake is injected by the script directive)
