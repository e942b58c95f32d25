"""Benchmarks behind megapose-bench (each returns a JSON-able dict)."""
