"""Files written whole or not at all, Parquet tables, content digests, photo headers and output names."""
