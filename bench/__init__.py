"""Benchmarks: latency tables printed with the machine noted (not run by `make test`)."""
