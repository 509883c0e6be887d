"""How the last processing of each run ended, for `dicvd ls` and the campaign page.

The campaign flow calls :func:`record_run` once per run, success or failure; the record is the
run's ``state.json`` (:meth:`storage.store.Store.write_run_state`).
"""
from __future__ import annotations

from storage.store import Store

#: stage states that mean nothing was computed for the run
UNCHANGED = ("Cached", "Stored")


def run_state_of(states: dict) -> str:
    """Completed when some stage computed, Cached when every stage was current (or read as stored)."""
    names = [s for s in states.values() if isinstance(s, str)]
    return "Cached" if names and all(s in UNCHANGED for s in names) else "Completed"


def current_flow_run_id() -> str | None:
    """The id of the flow run this is called from (None outside a flow run)."""
    from prefect.runtime import flow_run
    return flow_run.get_id()


def record_run(store_root: str, campaign: str, run: str, states: dict, failure: dict | None = None,
               flow_run_id: str | None = None) -> None:
    """Write ``run``'s state.json: Failed with the stage and reason of ``failure`` (the campaign
    flow's ``{"run", "stage", "message"}``), else Completed or Cached from its stage ``states``.
    ``flow_run_id``: the flow run that processed it (default: the one this is called from)."""
    store = Store(store_root)
    stages = {k: v for k, v in (states or {}).items() if isinstance(v, str)}
    fr_id = flow_run_id or current_flow_run_id()
    if failure is not None:
        store.write_run_state(campaign, run, "Failed", reason=failure["message"], stage=failure["stage"],
                              flow_run_id=fr_id, stages=stages)
    else:
        store.write_run_state(campaign, run, run_state_of(stages), flow_run_id=fr_id, stages=stages)


def flow_run_id_hooks() -> tuple[list, dict]:
    """``(ids, options)``: ``flow.with_options(**options)`` appends the id of its flow run to ``ids``
    when it ends, for a record made after the flow returned (`dicvd run`)."""
    ids: list[str] = []

    def hook(flow, flow_run, state):
        ids.append(str(flow_run.id))

    return ids, {"on_completion": [hook], "on_failure": [hook]}
