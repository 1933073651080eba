"""Batch replay of recorded sessions through the algorithm variants (lunaa replay)."""
