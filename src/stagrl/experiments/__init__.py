"""Experiment drivers: evaluation against the paper's tables and benchmarks."""
