"""Benchmarks: ``python -m agof_viz.bench speed`` (more subcommands come with later issues)."""
