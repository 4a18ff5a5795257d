"""Prefect flows and the bimlabel command line."""
