"""Shared test helpers (import as ``tests.helpers``: every test folder may have its own conftest)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def run_cli(*args, store=None, env=None, input=None):
    """Invoke the dicvd command in-process; returns the click Result."""
    from click.testing import CliRunner
    from flows.cli import main
    argv = (["--store", str(store)] if store else []) + [str(a) for a in args]
    return CliRunner().invoke(main, argv, env=env, input=input, catch_exceptions=False)
