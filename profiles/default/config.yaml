# Local defaults: snakemake --profile profiles/default
cores: 2
rerun-incomplete: true
printshellcmds: true
