"""The real firmware binary in the loop: simavr co-simulation with the physics (issue 6)."""
