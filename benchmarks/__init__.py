"""Benchmarks: runtime/param table, query scaling, retrieval. Never run by pytest."""
