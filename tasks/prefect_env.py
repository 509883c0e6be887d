"""Prefect settings for offline local use, applied before Prefect is imported.

Without a user's PREFECT_API_URL, Prefect runs in its local (ephemeral) mode with its home under the
store, analytics off and quiet logs; a user who sets PREFECT_API_URL gets their own server and
their own settings for everything they set themselves.
"""
from __future__ import annotations

import os
from pathlib import Path

DEFAULTS = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    "PREFECT_LOGGING_LOG_PRINTS": "false",
    "PREFECT_UI_ENABLED": "false",
    "PREFECT_CLI_PROMPT": "false",
    "PREFECT_RESULTS_PERSIST_BY_DEFAULT": "true",
}


def configure_prefect(store_root: Path) -> dict[str, str]:
    """Set Prefect's environment for a dicvd process; returns what was set.

    Must run before ``import prefect``: Prefect reads some settings (logging) at import.
    Settings the user already exported are kept.
    """
    applied = {}
    wanted = dict(DEFAULTS)
    wanted["PREFECT_HOME"] = str(Path(store_root).resolve() / ".prefect")
    if os.environ.get("PREFECT_API_URL"):
        wanted.pop("PREFECT_UI_ENABLED")
    for k, v in wanted.items():
        if k not in os.environ:
            os.environ[k] = v
            applied[k] = v
    Path(os.environ["PREFECT_HOME"]).mkdir(parents=True, exist_ok=True)
    return applied
