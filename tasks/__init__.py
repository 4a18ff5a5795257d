"""Thin Prefect tasks over bimlabel_core."""
