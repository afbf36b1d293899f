"""Benchmark suites behind bin/bench.py (not part of the installed package)."""
