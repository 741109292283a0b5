"""Compiled kernels: plain functions over floats and arrays (numba), no objects, no units.

Everything above this package (model, simulation, node, replay, studies) drives the
dynamics through :func:`kernel.run_block`.
"""
