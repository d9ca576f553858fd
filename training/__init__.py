"""SCFlow2-Lite training: the synthetic data engine (`data`), the torch model (`model`), the
training loop (`loop`), the benchmarks (`bench`) and the kit for training on an offline machine
(`offline`). `train`, `evaluate`, `bench_noise` and `burst` are the command-line entry points."""
