"""Benchmarks and (with issue #6) ATE/RPE evaluation."""
