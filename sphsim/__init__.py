"""sphsim: smoothed particle hydrodynamics for astrophysical gas dynamics (Numba)."""

__version__ = "0.1.0"
