# kneeflow: subject-specific knee mechanics, images to prediction.
# Run: `make run` (or `snakemake --cores 2`). Config: config/config.yaml, config/subjects.tsv.
from pathlib import Path

from snakemake.utils import min_version

min_version("9.0")


configfile: str(Path(workflow.basedir) / "config" / "config.yaml")


include: "rules/common.smk"


wildcard_constraints:
    subject="|".join(SUBJECTS),
    trial="[^/]+",


include: "rules/demo.smk"
include: "rules/segment.smk"
include: "rules/musculoskeletal.smk"
include: "rules/knee.smk"
include: "rules/calibrate.smk"
include: "rules/predict.smk"


rule all:
    input:
        all_targets(),
    default_target: True
