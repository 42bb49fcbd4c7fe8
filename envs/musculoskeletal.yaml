# Stage 2 environment; mirrors the pyproject dependencies (pins in requirements.lock).
channels:
  - conda-forge
dependencies:
  - python=3.11
  - numpy=2.4
  - scipy=1.17
  - pandas=3.1
  - pyyaml=6.0
  - trimesh=5.2
  - rtree=1.4
  - numba=0.68
  - pip
  - pip:
      - pybullet==3.2.7
      - osqp==1.1.3
      - ezc3d==1.7.2
      - -e ../
