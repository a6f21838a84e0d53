"""The building simulator behind the sample log, the tests and the benchmarks."""
