# Knee-model and calibration environment (assembly, equilibrium, EF/FE contact, design of experiments); mirrors pyproject (pins in requirements.lock).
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
      - osqp==1.1.3
      - scikit-fem==12.0.2
      - netgen-mesher==6.2.2608
      - manifold3d==3.5.5
      - scikit-optimize==0.10.2
      - -e ../
