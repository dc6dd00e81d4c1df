"""Benchmarks: `stagrl bench` (simulator, decision latency, evaluation, training)."""
