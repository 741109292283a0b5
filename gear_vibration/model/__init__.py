"""The gear pair model before the kernel: geometry, tooth pair stiffness, the packed gear pair, modal analysis."""
