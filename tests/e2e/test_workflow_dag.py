"""The Snakemake workflow through its 9.x Python API: the DAG of the default config."""
from snakemake.api import SnakemakeApi
from snakemake.settings.types import (ConfigSettings, DAGSettings, OutputSettings, ResourceSettings)


def test_dry_run_of_default_config_plans_demo_and_segmentation(repo, tmp_path):
    with SnakemakeApi(OutputSettings(quiet={"all"})) as api:
        workflow_api = api.workflow(resource_settings=ResourceSettings(cores=2),
                                    config_settings=ConfigSettings(),
                                    snakefile=repo / "Snakefile", workdir=tmp_path)
        dag_api = workflow_api.dag(dag_settings=DAGSettings())
        dag_api.execute_workflow(executor="dryrun")
    # a dry run writes nothing but Snakemake's own bookkeeping
    written = [p for p in tmp_path.rglob("*") if p.is_file() and ".snakemake" not in p.parts]
    assert written == []


def test_rules_declare_log_benchmark_threads_params(repo):
    import re

    for smk in (repo / "rules").glob("*.smk"):
        text = smk.read_text()
        for rule_body in re.split(r"\nrule ", text)[1:]:
            name = rule_body.split(":")[0]
            for directive in ("log:", "benchmark:", "threads:", "conda:"):
                assert directive in rule_body, f"{smk.name}: rule {name} has no {directive}"
            if "script:" in rule_body or "shell:" in rule_body:
                assert "params:" in rule_body, f"{smk.name}: rule {name} has no params:"
