"""Containers, I/O, the Stage protocol, pipelines, registries, the metric table and run reports."""
