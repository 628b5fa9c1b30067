"""Benchmarks, run as modules from the repository root: ``python -m benchmarks.NAME --help``.

Results go to benchmarks/results/, summarised in BENCHMARKS.md;
scene builders shared with the tests come from ``tests.helpers``; one-off tools (kernel A/B
harness, fits) are in benchmarks/tools/.
"""
