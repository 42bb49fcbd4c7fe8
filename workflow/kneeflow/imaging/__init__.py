"""Volumes (NIfTI I/O with validation) and phantom CT synthesis from closed meshes."""
