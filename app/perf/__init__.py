"""Benchmarks for ``microneuro perf``: each section times one stage over many cycles."""
