"""Prefect tasks: one per stage, thin. Importing this package registers every stage."""
from tasks import calibrate, ingest, report  # noqa: F401
