"""Prefect tasks: one per stage, thin.

Importing this package imports nothing heavy, so :mod:`tasks.prefect_env` can configure Prefect
first; :func:`register_all` imports the stage modules, which registers their stages.
"""


def register_all() -> None:
    from tasks import acquire, calibrate, ingest, report, sideslip  # noqa: F401
    from tasks import slipratio  # noqa: F401
    from tasks import terrain_stereo  # noqa: F401
    from tasks import terrain_grid  # noqa: F401
    from tasks import terrain_profile  # noqa: F401
    from tasks import terrain_register  # noqa: F401
