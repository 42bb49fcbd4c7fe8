# The CI end-to-end run (tests/e2e/test_workflow_run.py): the default config with a small
# calibration design and gain tuning, so that `make test` stays within its time budget. The
# default sizes (64 + 30 evaluations, 20 tuning points) and their acceptance checks run in
# tests/e2e/test_workflow_default_run.py (marked slow: `make test-all`).
calibration:
  design_points: 16
  refinement_calls: 4
  polish_iterations: 1
  polish_starts: 1
prediction:
  tuning_points: 4
