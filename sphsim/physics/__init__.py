"""Physics kernels: numpy/numba only; never imports config, CLI or I/O."""
