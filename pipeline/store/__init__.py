"""Outputs on disk: atomic writes, locks, Parquet tables, the shard engine, OUT's dataset marker."""
