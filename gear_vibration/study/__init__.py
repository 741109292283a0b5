"""Design studies: sweeps over speed, torque and relief designs; the study report."""
