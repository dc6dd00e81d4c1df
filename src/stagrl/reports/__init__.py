"""Reports: docs/results.md and docs/performance.md from their data, and the figures."""
