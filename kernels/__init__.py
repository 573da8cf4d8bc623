"""Hot array kernels, each with a pure-JAX twin; imported as `mjxgrip.kernels`."""
