"""Benchmarks: throughput against a decode-only baseline (not timed tests)."""
