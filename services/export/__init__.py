"""Exports of recorded sessions (and replay results) as CSV / Parquet for pandas and R."""
