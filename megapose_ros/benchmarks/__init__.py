"""Benchmarks of the running node (over real DDS topics): `megapose-bench node`."""
