"""Rule musculoskeletal: stage 2 on one trial (thin wrapper of kneeflow.ms.stage.run_ms)."""
from kneeflow.ms.stage import run_ms
from kneeflow.snakemake_support import run_rule


def main():
    inputs = snakemake.input
    run_ms(inputs.model, inputs.markers, snakemake.params.out, grf_path=inputs.get("grf"),
           external_loads_path=inputs.get("external_loads"), reserves_path=inputs.get("reserves"),
           secondary_table=inputs.get("secondary_table"), geometry_dir=snakemake.params.geometry,
           config_section=dict(snakemake.params.ms), static_path=inputs.get("static"),
           mass_kg=float(snakemake.params.mass_kg))


run_rule(snakemake, main)  # noqa: F821 (snakemake is injected by the script directive)
