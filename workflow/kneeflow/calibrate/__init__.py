"""Stage 3: knee-extension calibration of ligament properties (measured kinematics, design of
experiments, Bayesian refinement, sensitivity)."""
