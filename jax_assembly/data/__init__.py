"""Data subsystem: procedural shapes, cuts and fractures, on-disk benchmark, loaders."""
