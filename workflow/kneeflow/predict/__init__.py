"""Stage 4: load-controlled prediction of a weight-bearing activity (PID-controlled quadriceps
force and internal-external torque). In progress: the controllers."""
