"""Benchmarks: the runner (every method on the same sequences), metrics, reports, renders, tuning."""
