"""Rule predict: the load-controlled prediction of one trial (thin wrapper of
kneeflow.predict.stage.run_prediction). The rule's threads are the gain tuning's worker
processes, each single-threaded (BLAS too)."""
from kneeflow.predict.stage import run_prediction
from kneeflow.snakemake_support import run_rule


def main():
    params = snakemake.input.get("params", None)
    run_prediction(snakemake.input.knee, params, snakemake.input.targets, snakemake.params.loads,
                   snakemake.params.out, dict(snakemake.params.section), workers=int(snakemake.threads))


run_rule(snakemake, main, blas_threads=1)  # noqa: F821 (snakemake is injected by the script directive)
