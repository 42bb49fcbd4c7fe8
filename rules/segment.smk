# Stage 1: CT (+ optional label map) -> meshes, placed implants, landmarks, QC.


rule segment:
    input:
        unpack(segment_inputs),
    output:
        meshes=expand("results/{{subject}}/meshes/{bone}.stl", bone=BONES),
        labels="results/{subject}/segmentation/labels.nii.gz",
        landmarks="results/{subject}/segmentation/landmarks.json",
        overview=report("results/{subject}/segmentation/overview.png", category="Segmentation",
                         caption="../workflow/report/segmentation_overview.rst"),
        qc=report("results/{subject}/segmentation/qc.json", category="Segmentation",
                  caption="../workflow/report/segmentation_qc.rst"),
    params:
        segment=config["segment"],
        side=lambda wc: subject(wc)["side"],
        reference=lambda wc: subject(wc).get("reference_meshes"),
        out=lambda wc: f"results/{wc.subject}",
    log:
        "logs/{subject}/segment.log",
    benchmark:
        "benchmarks/results/{subject}/segment.tsv"
    threads: 2
    conda:
        "../envs/segment.yaml"
    script:
        "../workflow/scripts/segment.py"
