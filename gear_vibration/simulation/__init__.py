"""Simulation drivers over the kernel: the block stepper and the steady-state run."""
