"""Batch experiment jobs (gridworld reproduction) behind the CLI."""
