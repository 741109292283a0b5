"""Analysis of predicted time histories: spectra in mesh orders, sweeps' read-offs."""
