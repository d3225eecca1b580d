"""Benchmark functions behind `matview bench`: each returns a JSON-safe dict of measured figures."""
