# Stage 1 (and demo) environment; mirrors the pyproject dependencies (pins in requirements.lock).
channels:
  - conda-forge
dependencies:
  - python=3.11
  - numpy=2.4
  - scipy=1.17
  - pandas=3.1
  - scikit-image=0.26
  - nibabel=5.5
  - trimesh=5.2
  - rtree=1.4
  - networkx=3.6
  - pyyaml=6.0
  - jsonschema=4.26
  - pip
  - pip:
      - fast-simplification==0.2.0
      - manifold3d==3.5.5
      - -e ../
