"""The campaign page and the run pages, checked in a real browser.

A small demo-like campaign (two simulated side-slip runs at 320x240 and one run whose DAQ log
is refused) is processed once per module; headless Chromium from Debian's packages
(/usr/bin/chromium, installed by `make setup`), driven by Playwright through its
``executable_path``, loads each page: every plot decoded (natural size > 0), every link resolving
(files exist, anchors exist), no errors in the console. Screenshots go to a temporary folder
(``DICVD_SCREENSHOTS=DIR`` keeps them there).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pandas as pd
import pytest
import yaml

from storage.store import Store, StageInfo
from storage.tables import read_table
from tests.helpers import run_cli

CHROMIUM = Path("/usr/bin/chromium")
CAMPAIGN = "mini"
RUNS = ("slow", "broken", "fast")    # spec order: the failed run in the middle


def _small_campaign(out: Path) -> Path:
    """Two flat-road side-slip runs (set points 0 and 5 deg, 10 and 20 km/h, 48 frames of
    320x240) and a third whose DAQ log has an infinite trigger sample (refused by ingest)."""
    from dicvd.sim.demo import _rebase
    from dicvd.sim.scenarios import write_scenario
    small = {"width_px": 320, "height_px": 240, "n_frames": 48, "slip_setpoints_deg": (0.0, 5.0)}
    runs = []
    rig = None
    for name, seed, kmh in (("slow", 1, 10.0), ("fast", 2, 20.0)):
        s = yaml.safe_load(write_scenario("sideslip_flat", out / name, seed=seed, overrides={
            **small, "speed_start_km_h": kmh, "speed_end_km_h": kmh}).read_text())
        r = _rebase(s["runs"][0], name)
        r["name"] = name
        runs.append(r)
        rig = rig or _rebase(s["rig"], name)
    broken = json.loads(json.dumps(runs[0]))
    broken["name"] = "broken"
    daq = (out / runs[0]["daq"]["file"]).read_text().splitlines()
    daq[100] = "0.0099,inf," + daq[100].split(",")[2]          # row 100: an infinite trigger sample
    (out / "broken_daq.csv").write_text("\n".join(daq) + "\n")
    broken["daq"]["file"] = "broken_daq.csv"
    spec = {"campaign": CAMPAIGN, "description": "small demo-like campaign for the page tests", "rig": rig,
            "runs": [runs[0], broken, runs[1]]}
    path = out / "campaign.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def campaign(prefect, tmp_path_factory):
    """The processed campaign: (store root, campaign run's CLI result)."""
    out = tmp_path_factory.mktemp("pages")
    spec = _small_campaign(out / "sim")
    r = run_cli("campaign", "run", spec, store=out / "store")
    return out / "store", r


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: `make setup` installs Debian's chromium (APT_PKGS)")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def screens(tmp_path_factory) -> Path:
    d = os.environ.get("DICVD_SCREENSHOTS")
    if d:
        Path(d).mkdir(parents=True, exist_ok=True)
        return Path(d)
    return tmp_path_factory.mktemp("screens")


def check_page(browser, path: Path, screenshot: Path) -> dict:
    """Load ``path`` in Chromium; assert every image decoded, every link resolving, a quiet
    console, no horizontal overflow; save a full-page screenshot. Returns {images, links, page} (the page left open)."""
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    errors = []
    page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    page.goto(path.as_uri(), wait_until="load")
    images = page.evaluate("Array.from(document.images).map(i => ({complete: i.complete, "
                           "w: i.naturalWidth, h: i.naturalHeight, src: i.src.slice(0, 40)}))")
    bad = [i for i in images if not (i["complete"] and i["w"] > 0 and i["h"] > 0)]
    assert not bad, f"{path}: images not rendered: {bad}"
    links = page.evaluate("Array.from(document.querySelectorAll('a[href]')).map(a => ({href: a.href, "
                          "raw: a.getAttribute('href'), text: a.textContent}))")
    for link in links:
        url = urlparse(link["href"])
        assert url.scheme == "file", f"{path}: a link leaves the store: {link}"
        target = Path(unquote(url.path))
        assert target.exists(), f"{path}: link {link['raw']!r} ({link['text']}) -> {target}: missing"
        if url.fragment:
            assert target.resolve() == path.resolve(), link
            assert page.evaluate("id => !!document.getElementById(id)", unquote(url.fragment)), \
                f"{path}: anchor #{url.fragment} has no element"
    # nothing wider than the window: a wide table scrolls inside the page
    width = page.evaluate("document.documentElement.scrollWidth")
    assert width <= 1200, f"{path}: the page is {width} px wide in a 1200 px window"
    page.screenshot(path=str(screenshot), full_page=True)
    assert not errors, f"{path}: {errors}"
    return {"images": images, "links": links, "page": page}


def test_campaign_run_writes_the_page_with_failed_run_listed(campaign):
    store, r = campaign
    assert r.exit_code == 2, r.output            # the broken run failed; the others were processed
    page = Store(store).campaign_page(CAMPAIGN)
    assert f"campaign page: {page}" in r.output
    html = page.read_text()
    assert "broken_daq.csv" in html               # the failed run's reason names the refused file
    for run in RUNS:
        assert f"runs/{run}/" in html or run == "broken"


def test_pages_in_a_browser(campaign, browser, screens):
    store, _ = campaign
    st = Store(store)
    cp = st.campaign_page(CAMPAIGN)
    got = check_page(browser, cp, screens / "campaign.png")
    page = got["page"]
    # every run is a row of the runs table with its state; the failed one with the reason
    rows = page.evaluate("""Array.from(document.querySelectorAll('h2')).find(h => h.textContent === 'Runs')
        .nextElementSibling.nextElementSibling.querySelectorAll('tbody tr')""" + ".length")
    assert rows == 3
    cells = page.evaluate("""(() => { const t = Array.from(document.querySelectorAll('h2'))
        .find(h => h.textContent === 'Runs').nextElementSibling.nextElementSibling;
        return Array.from(t.querySelectorAll('tbody tr')).map(tr =>
            Array.from(tr.children).map(c => c.textContent)); })()""")
    by_run = {c[0]: c for c in cells}
    assert set(by_run) == set(RUNS)
    assert by_run["slow"][1] == by_run["fast"][1] == "Completed"
    assert by_run["broken"][1] == "Failed" and "ingest" in by_run["broken"][2] and "broken_daq.csv" in by_run["broken"][2]
    # trends (4 figures), calibration has no plots here; the two good runs' plots are linked
    assert len(got["images"]) == 4
    plot_links = [x for x in got["links"] if "/stages/compare/" in x["raw"]]
    assert {x["raw"].split("/")[1] for x in plot_links} == {"slow", "fast"}
    # from the campaign page to a run's plots: click the run, its page shows them
    page.click("a[href='runs/fast/stages/report/report.html'] >> nth=0")
    page.wait_for_load_state("load")
    assert page.url.endswith("runs/fast/stages/report/report.html")
    n = page.evaluate("Array.from(document.images).filter(i => i.complete && i.naturalWidth > 0).length")
    assert n >= 4
    page.close()
    for run in ("slow", "fast"):
        got = check_page(browser, st.stage_dir(CAMPAIGN, run, "report") / "report.html", screens / f"run-{run}.png")
        assert len(got["images"]) >= 4        # frame intervals, DAQ, side-slip comparison plots, PSD
        got["page"].close()


def test_table_5_1_across_runs_is_each_runs_table(campaign):
    """The campaign's table 5.1 holds exactly each good run's own table_5_1.parquet (same set
    points, sources, RMS / Mean / STD) and leaves the failed run out."""
    from dicvd.campaign_report import table_5_1_across_runs
    from tasks.campaign_report import build_campaign_page
    store, _ = campaign
    st = Store(store)
    _, runs, _ = build_campaign_page(st, CAMPAIGN)
    t51 = table_5_1_across_runs(runs)
    assert sorted(set(t51.index.get_level_values("run"))) == ["fast", "slow"]
    assert [c[0] for c in t51.columns[::3]] == ["correvit", "planar", "pose"]
    for run in ("slow", "fast"):
        own = read_table(st.stage_dir(CAMPAIGN, run, "compare") / "table_5_1.parquet").set_index("setpoint_deg")
        mine = t51.loc[run]
        mine.columns = [f"{a} {b}" for a, b in mine.columns]
        pd.testing.assert_frame_equal(mine[own.columns], own, check_names=False)
    html = st.campaign_page(CAMPAIGN).read_text()
    assert f"{t51.loc[('fast', 5.0), ('planar', 'Mean')]:.3f}" in html
    # the simulated truth: each good run's planar mean at 5 deg is within 0.1 deg of the set point
    assert abs(t51.loc[("slow", 5.0), ("planar", "Mean")] - 5.0) < 0.1


def test_prefect_artifacts_of_the_campaign_and_every_run(campaign):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
    store, _ = campaign
    page = Store(store).campaign_page(CAMPAIGN)
    keys = [f"dicvd-{CAMPAIGN}-{k}" for k in ("campaign", "runs", "sideslip", "table-5-1", "page")] + \
        [f"dicvd-{CAMPAIGN}-{r}-{k}" for r in ("slow", "fast") for k in ("report", "page", "sideslip")]
    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=keys)))
    latest = {}
    for a in sorted(arts, key=lambda a: a.created):
        latest[a.key] = a
    assert set(latest) == set(keys)
    assert page.as_uri() in latest[f"dicvd-{CAMPAIGN}-page"].data   # a link artifact: [text](uri)
    md = latest[f"dicvd-{CAMPAIGN}-campaign"].data
    assert "| broken |" in md and "Failed" in md and "broken_daq.csv" in md
    rows = json.loads(latest[f"dicvd-{CAMPAIGN}-runs"].data)
    assert [r["run"] for r in rows] == list(RUNS)
    t51 = json.loads(latest[f"dicvd-{CAMPAIGN}-table-5-1"].data)
    assert {(r["run"], r["setpoint_deg"]) for r in t51} == {(r, sp) for r in ("slow", "fast") for sp in (0.0, 5.0)}
    run_page = Store(store).stage_dir(CAMPAIGN, "fast", "report") / "report.html"
    assert run_page.absolute().as_uri() in latest[f"dicvd-{CAMPAIGN}-fast-page"].data


def test_dicvd_report_rewrites_the_page_from_the_store(campaign, tmp_path):
    store, _ = campaign
    copy = tmp_path / "store"
    shutil.copytree(store, copy, symlinks=True, ignore=shutil.ignore_patterns(".prefect"))
    st = Store(copy)
    st.campaign_page(CAMPAIGN).unlink()
    # a run whose report was removed since: no longer Completed, and said why
    shutil.rmtree(st.stage_dir(CAMPAIGN, "fast", "report").resolve())
    st.stage_dir(CAMPAIGN, "fast", "report").unlink()
    r = run_cli("report", CAMPAIGN, store=copy)
    assert r.exit_code == 0, r.output
    assert f"campaign page: {st.campaign_page(CAMPAIGN)}" in r.output
    lines = {ln.split()[0]: ln.split(None, 1)[1] for ln in r.output.splitlines() if ln.startswith("  ")}
    # the broken run: its state.json (the campaign flow's record) says Failed; without one, the
    # store has nothing of it. fast: no longer Completed, whatever its state.json says
    broken = "Failed" if (st.run_dir(CAMPAIGN, "broken") / "state.json").exists() else "Not processed"
    assert lines["slow"] == "Completed" and lines["fast"] == "Incomplete" and lines["broken"] == broken
    html = st.campaign_page(CAMPAIGN).read_text()
    assert "no report in the store" in html
    r = run_cli("report", "nope", store=copy)
    assert r.exit_code == 2 and "no campaign 'nope'" in r.output and CAMPAIGN in r.output


def _info(stage, fp, inputs=None, status="complete"):
    return StageInfo("c", "r", stage, status, fp, "1", 1.0, "2026-12-18T10:00:00.000Z", 0,
                     {"inputs": inputs or {}})


def test_run_state_from_the_store_and_from_state_json(tmp_path):
    from tasks.campaign_report import run_state, stored_state
    st = Store(tmp_path / "store")
    good = {"ingest": _info("ingest", "i1"), "estimate": _info("estimate", "e2", {"ingest": "i1"}),
            "compare": _info("compare", "c1", {"estimate": "e2", "ingest": "i1"}),
            "report": _info("report", "r1", {"compare": "c1", "calibrate": "k1"})}
    assert stored_state(st, "c", "r", good, {"calibrate": "k1"})["state"] == "Completed"
    # estimate recomputed (e3), compare failed afterwards: compare still holds the old numbers
    stale = {**good, "estimate": _info("estimate", "e3", {"ingest": "i1"})}
    s = stored_state(st, "c", "r", stale, {"calibrate": "k1"})
    assert s["state"] == "Stale" and s["stage"] == "compare" and "estimate" in s["reason"]
    s = stored_state(st, "c", "r", good, {"calibrate": "k2"})   # a new calibration since
    assert s["state"] == "Stale" and s["stage"] == "report"
    s = stored_state(st, "c", "r", {k: v for k, v in good.items() if k != "report"}, {"calibrate": "k1"})
    assert s["state"] == "Incomplete" and "no report" in s["reason"]
    assert stored_state(st, "c", "r", {}, {})["state"] == "Not processed"
    # a partial recording is Completed, and said so
    acq = StageInfo("c", "r", "acquire", "complete", "a1", "1", 1.0, None, 0, {"recording": {"status": "partial"}})
    s = stored_state(st, "c", "r", {"acquire": acq, **good}, {"calibrate": "k1"})
    assert s["state"] == "Completed" and "partial recording" in s["reason"]
    # this flow run's outcome, then the run's state.json (the campaign flow's record) first
    s = run_state(st, "c", "r", good, {"calibrate": "k1"}, failure={"run": "r", "stage": "track", "message": "m"})
    assert (s["state"], s["stage"], s["reason"]) == ("Failed", "track", "m")
    assert run_state(st, "c", "r", good, {"calibrate": "k1"}, flow_states={"ingest": "Cached"})["state"] == "Cached"
    d = st.run_dir("c", "r")
    d.mkdir(parents=True)
    (d / "state.json").write_text(json.dumps({"state": "Failed", "reason": "camera file still being copied",
                                              "stage": "ingest", "finished_utc": "2026-12-18T11:00:00Z",
                                              "flow_run_id": "x"}))
    s = run_state(st, "c", "r", good, {"calibrate": "k1"})
    assert (s["state"], s["reason"], s["stage"]) == ("Failed", "camera file still being copied", "ingest")


def test_key_figures_and_failed_runs_stay_out_of_the_numbers():
    from dicvd.campaign_report import RunSummary, campaign_html, campaign_sections, sideslip_key_figures
    cmp = pd.DataFrame({"segment": ["0 deg", "0 deg", "5 deg", "5 deg"], "setpoint_deg": [0.0, 0.0, 5.0, 5.0],
                        "source": ["planar", "correvit"] * 2, "slip_rms_deg": [0.1, 1.0, 5.1, 5.5],
                        "slip_mean_deg": [0.1, 0.5, 5.1, 5.3], "slip_std_deg": [0.02, 1.0, 0.04, 2.0],
                        "slip_mean_error_deg": [0.1, 0.5, 0.1, 0.3], "slip_rms_error_deg": [0.1, 1.0, 0.1, 1.1],
                        "speed_error_pct": [1.0, np.nan, 3.0, np.nan]})
    k = sideslip_key_figures(cmp, None)
    assert k[("planar", "bias deg")] == pytest.approx(0.1) and k[("planar", "STD deg")] == pytest.approx(0.03)
    assert k[("planar", "speed err %")] == pytest.approx(2.0) and ("correvit", "speed err %") not in k
    assert list(k)[0][0] == "correvit"
    runs = [RunSummary("a", "Completed", comparison=cmp, page="runs/a/stages/report/report.html"),
            RunSummary("b", "Stale", reason="compare was computed from another estimate", comparison=cmp * 1)]
    html = campaign_html("c", campaign_sections("c", runs, spec={"campaign": "c"}, versions={"dicvd": "0.1"}))
    assert "Not current (left out of the tables and trends below): b (Stale)" in html
    assert html.count("<a href='runs/a/stages/report/report.html'>a</a>") >= 2   # runs + key figures tables
    assert ">b</th>" in html and "compare was computed from another estimate" in html


@pytest.fixture(scope="module")
def slip_campaign(prefect, tmp_path_factory):
    """A slip-ratio campaign (the contact-patch camera's own rig): 12 frames of 320x240."""
    from dicvd.sim.scenarios import write_scenario
    out = tmp_path_factory.mktemp("slip-pages")
    spec = write_scenario("slip_ratio_brake", out / "sim", seed=0,
                          overrides={"n_frames": 12, "width_px": 320, "height_px": 240})
    r = run_cli("campaign", "run", spec, store=out / "store")
    assert r.exit_code == 0, r.output
    st = Store(out / "store")
    return st, st.campaigns()[0]


def test_slip_ratio_pages_in_a_browser(slip_campaign, browser, screens):
    """The slip-ratio branch's run page (its sections come through @report_sections) and the
    campaign page of a campaign without side-slip."""
    st, camp = slip_campaign
    run_page = st.stage_dir(camp, "run01", "report") / "report.html"
    got = check_page(browser, run_page, screens / "run-slip-ratio.png")
    assert got["page"].locator("h2", has_text="Slip ratio").count() >= 1
    assert len(got["images"]) >= 3
    got["page"].close()
    got = check_page(browser, st.campaign_page(camp), screens / "campaign-slip-ratio.png")
    cells = got["page"].evaluate("""(() => { const t = Array.from(document.querySelectorAll('h2'))
        .find(h => h.textContent === 'Runs').nextElementSibling.nextElementSibling;
        return Array.from(t.querySelectorAll('tbody tr')).map(tr =>
            Array.from(tr.children).map(c => c.textContent)); })()""")
    assert [c[:2] for c in cells] == [["run01", "Completed"]] and "slip_ratio" in cells[0]
    assert got["page"].locator("h2", has_text="Side-slip").count() == 0     # no side-slip run: no table 5.1
    assert any(x["raw"] == "runs/run01/stages/report/report.html" for x in got["links"])
    got["page"].close()
