"""Three small stages a -> b -> c for testing the caching mechanism itself, and a flow over them.

They do real (tiny) work on files so that reruns are visible in outputs and manifests.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

from prefect import flow

from storage.store import Store
from tasks.stage import StageRunner, stage


@dataclass(frozen=True)
class AParams:
    n: int = 3
    slow_s: float = 0.0        # sleep between writes: lets a test kill the process mid-write


@stage("toy_a", version="1", params=AParams)
def toy_a(ctx):
    p = ctx.params
    with open(ctx.out / "numbers.txt", "w") as f:
        for i in range(p.n):
            f.write(f"{i}\n")
            f.flush()
            if p.slow_s:
                marker = os.environ.get("TOY_MARKER")
                if marker and i == 1:
                    open(marker, "w").write("writing")
                time.sleep(p.slow_s)
    return {"n": p.n}


@dataclass(frozen=True)
class BParams:
    k: int = 2


@stage("toy_b", version="1", params=BParams, upstream=("toy_a",))
def toy_b(ctx):
    nums = [int(x) for x in (ctx.input_dir("toy_a") / "numbers.txt").read_text().split()]
    (ctx.out / "scaled.txt").write_text("\n".join(str(ctx.params.k * x) for x in nums))
    return {"sum": ctx.params.k * sum(nums)}


@dataclass(frozen=True)
class CParams:
    label: str = "c"


@stage("toy_c", version="1", params=CParams, upstream=("toy_b",))
def toy_c(ctx):
    total = sum(int(x) for x in (ctx.input_dir("toy_b") / "scaled.txt").read_text().split())
    (ctx.out / "total.txt").write_text(f"{ctx.params.label}={total}")
    return {"total": total}


@flow(name="toy")
def toy_flow(store_root: str, overrides: dict | None = None, force: list | None = None,
             start_at: str | None = None) -> dict:
    r = StageRunner(Store(store_root), "toy", "run01", {}, overrides or {}, force or (), start_at)
    a = r("toy_a")
    b = r("toy_b", a)
    r("toy_c", b)
    return r.states


if __name__ == "__main__":  # used by the SIGKILL test: python tests/toy_stages.py STORE N SLOW
    import json
    import sys
    print(json.dumps(toy_flow(sys.argv[1], {"toy_a": {"n": int(sys.argv[2]), "slow_s": float(sys.argv[3])}})))
