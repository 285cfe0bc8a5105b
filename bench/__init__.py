"""nerfkern's microbenchmark suite: ``python -m bench.run`` (see bench/README.md)."""
