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


def write_sideslip_campaign(out_dir, n_runs: int, overrides: dict | None = None, seed: int = 0,
                            campaign: str = "multi", methods: list | None = None) -> Path:
    """A campaign of ``n_runs`` simulated side-slip runs (``sideslip_flat``, seeds ``seed``..) on the
    first run's rig file; returns its campaign.yaml. Paths are relative to ``out_dir``.
    ``methods``: the side-slip methods of every run (default: the scenario's)."""
    import yaml
    from dicvd.sim.demo import _rebase
    from dicvd.sim.scenarios import write_scenario
    out_dir = Path(out_dir)
    rig, runs = None, []
    for i in range(n_runs):
        name = f"run{i + 1:02d}"
        spec = yaml.safe_load(write_scenario("sideslip_flat", out_dir / name, seed=seed + i,
                                             overrides=dict(overrides or {})).read_text())
        rig = rig or _rebase(spec["rig"], name)
        run = _rebase(spec["runs"][0], name)
        run["name"] = name
        if methods:
            run["measurements"]["sideslip"]["methods"] = list(methods)
        runs.append(run)
    path = out_dir / "campaign.yaml"
    path.write_text(yaml.safe_dump({"campaign": campaign, "rig": rig, "runs": runs}, sort_keys=False))
    return path
