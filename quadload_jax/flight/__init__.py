"""Real flights as ground truth (docs/flight.md): flight records, their phases, the load's motion with the
measured attachment point prescribed, identification through the gradients, prediction windows and their
report."""
