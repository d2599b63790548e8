"""Benchmarks, run as ``python -m bench.<name>``; each prints a table whose last line is the headline."""
