# Run the same workflow on a SLURM cluster: snakemake --profile profiles/slurm
# Needs snakemake-executor-plugin-slurm (pip). Without SLURM accounting add
# `slurm-status-command: squeue` (see DESIGN notes).
executor: slurm
jobs: 50
latency-wait: 30
retries: 1
default-resources:
  mem_mb: 4000
  runtime: 60
set-resources:
  segment:
    mem_mb: 6000
    runtime: 30
