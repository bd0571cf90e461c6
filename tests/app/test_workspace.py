"""The engineer's workspace in a real browser (Debian's chromium through Playwright) against a real
server with the simulated cell, runs recorded through the API in the fixture: the runs table
filtered and a run opened, exports read back, training started from the page and followed to its
end, its per-fold table and Fig. 4.2, a model activated (and a refusal in words, and an override
with its reason), an expert run compared with a naive one, and the engineer's plots opened from a
link. No console errors; screenshots of each view go to artifacts/."""

from __future__ import annotations

import copy
import csv
import io
from collections.abc import Iterator
from datetime import date, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlmodel import Session

from app.db import make_engine
from app.settings import Settings
from app.tables import ModelRow
from tests.app.live import live_server
from tests.app.test_frontend import ARTIFACTS, Watched, ended, open_page, poll, sign_in
from tests.app.test_frontend import browser as browser  # the same Chromium fixture
from tests.app.test_frontend import shot as photograph
from tests.app.waits import wait_status

pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A server with three demonstrations on the whiteboard (two by the virtual expert, one by
    the naive operator, two cycles each) and one on another surface, recorded by the MES."""
    data = Path(tmp_path_factory.mktemp("workspace"))
    with live_server(data) as (base, keys):
        runs: dict[str, list[int]] = {"expert": [], "naive": [], "other": []}
        with httpx.Client(base_url=base, headers={"X-API-Key": keys["engineer"]}, timeout=60) as c:
            assert c.post("/api/v1/control", json={"location": "remote"}).status_code == 200
            surfaces = [s["name"] for s in c.get("/api/v1/surfaces").json()]
            other = next(s for s in surfaces if s != "whiteboard")
            plan = [
                ("expert", "whiteboard", 1),
                ("expert", "whiteboard", 2),
                ("naive", "whiteboard", 3),
                ("other", other, 4),
            ]
            for who, surface, seed in plan:
                body = {
                    "surface": surface,
                    "virtual_operator": "naive" if who == "naive" else "expert",
                    "cycles": 2,
                    "seed": seed,
                    "operator_label": f"{who}-{seed}",
                }
                r = c.post("/api/v1/demonstrations", json=body)
                assert r.status_code == 201, r.text
                assert wait_status(c, r.json()["id"], {}, timeout_s=300)["status"] == "completed"
                runs[who].append(int(r.json()["id"]))
        yield {"base": base, "keys": keys, "runs": runs, "other": other, "data": data}


def shot(page: Any, name: str) -> None:
    photograph(page, ARTIFACTS / f"workspace-{name}.png", full_page=True)


def engineer_page(browser: Any, cell: dict[str, Any]) -> Watched:
    w = open_page(browser, 1280, 800)
    sign_in(w.page, cell["base"], cell["keys"]["engineer"])
    return w


ROWS = "document.querySelectorAll('#runs-table tbody tr[data-run]').length"


def tick(page: Any, ids: list[int]) -> None:
    page.click(".tab[data-view=runs]")
    page.wait_for_selector("#runs-table tbody tr[data-run]")
    page.click("#runs-clear")
    for i in ids:
        page.check(f"input[data-pick='{i}']")


def test_the_runs_table_filters_on_the_server_and_a_run_opens_with_plots_and_colormap(
    browser, cell
) -> None:
    w = engineer_page(browser, cell)
    page = w.page
    page.click(".tab[data-view=runs]")
    page.wait_for_selector("#runs-table tbody tr[data-run]")
    assert page.locator("#runs-table tbody tr[data-run]").count() == 4
    # Filter: the whiteboard's demonstrations by the naive operator's label.
    page.wait_for_function("document.querySelectorAll('#rf-surface option').length > 2")
    page.select_option("#rf-surface", "whiteboard")
    page.wait_for_function(f"{ROWS} == 3")
    page.select_option("#rf-operator", "naive-3")
    page.wait_for_function(f"{ROWS} == 1")
    naive = cell["runs"]["naive"][0]
    assert page.locator(f"#runs-table tr[data-run='{naive}']").count() == 1
    assert "1–1 of 1" in page.inner_text("#runs-page")
    page.select_option("#rf-operator", "")
    page.wait_for_function(f"{ROWS} == 3")
    # The date range goes to the server as date-times (a bare date would be refused there).
    today = date.today()
    page.fill("#rf-since", (today - timedelta(days=1)).isoformat())
    page.fill("#rf-until", (today + timedelta(days=1)).isoformat())
    page.wait_for_function(f"{ROWS} == 3")
    page.fill("#rf-since", (today + timedelta(days=2)).isoformat())
    page.wait_for_function(f"{ROWS} == 0")
    page.fill("#rf-since", "")
    page.fill("#rf-until", "")
    page.wait_for_function(f"{ROWS} == 3")

    expert = cell["runs"]["expert"][0]
    page.click(f"button[data-open='{expert}']")
    page.wait_for_function("document.querySelectorAll('#run-plots .uplot').length === 4")
    page.wait_for_function(
        "document.getElementById('run-map-note').textContent.includes('points of')"
    )
    # The plots hold the server's envelope: data in every chart, and the cycle table is full.
    status = page.inner_text("#chart-run-fn")
    assert "min/max of 900 buckets" in status, status
    assert page.locator("#cycle-table tbody tr").count() == 2
    note = page.inner_text("#run-map-note")
    assert int(note.split(" points")[0]) > 100, note
    page.wait_for_function(
        "document.getElementById('ink-after-note').textContent.includes('% of the marked ink')"
    )
    # Zoom by dragging across a plot: the envelope is asked again for the narrower window.
    page.locator("#chart-run-fn .u-over").scroll_into_view_if_needed()
    box = page.locator("#chart-run-fn .u-over").bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] * 0.40, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.42, box["y"] + box["height"] / 2, steps=5)
    page.mouse.up()
    page.wait_for_function(
        "document.querySelector('#chart-run-fn').textContent.includes('full rate')"
    )
    shot(page, "runs")
    w.check()
    page.close()


DRAWN = "window.__console.plotter.drawn()"
VIEW = "JSON.parse(JSON.stringify(window.__console.plotter.view))"


def drawn_when(page: Any, condition: str) -> list[dict]:
    """The plots as drawn once `condition` (on `d`, the list of plots) holds."""
    page.wait_for_function(
        f"""(() => {{ const c = window.__console; const d = c && c.plotter ? c.plotter.drawn() : [];
        return d.length > 0 && d.every((p) => p.x.length > 0) && ({condition}); }})()"""
    )
    return page.evaluate(DRAWN)


def test_a_link_opens_the_engineer_s_plots_any_column_overlaid_by_cycle_zoomed_and_kept(
    browser, cell
) -> None:
    base, keys = cell["base"], cell["keys"]
    viewer = {"X-API-Key": keys["viewer"]}
    expert, naive = cell["runs"]["expert"][0], cell["runs"]["naive"][0]
    w = open_page(browser, 1920, 1080)
    page = w.page
    # A link, opened before signing in: the view comes up once signed in.
    link = f"{base}/#runs/{expert}?x=cycle&p=fh_n,fenv_n;fh_x&y0=0,30&with={naive}"
    page.goto(link)
    page.wait_for_selector("#signin", state="visible")
    page.fill("#key", keys["engineer"])
    page.click("#signin button[type=submit]")
    page.wait_for_selector("#view-runs", state="visible")
    d = drawn_when(page, "d.length === 2 && d[0].series.length === 4")
    assert [p["title"] for p in d] == ["F_h,n, F_env,n", "F_h,x"]
    assert d[0]["xLabel"] == "cycle" and d[0]["y"] == [0, 30]
    labels = [s["label"] for s in d[0]["series"]]
    assert labels == [
        f"run {expert} F_h,n",
        f"run {expert} F_env,n",
        f"run {naive} F_h,n",
        f"run {naive} F_env,n",
    ], labels
    # Both runs on one cycle axis, as the server's envelopes give them (900 buckets from 0).
    for run in (expert, naive):
        env = httpx.get(
            f"{base}/api/v1/runs/{run}/envelope",
            params={"x": "cycle", "buckets": 900, "columns": "fh_n,fenv_n"},
            headers=viewer,
        ).json()
        shown = next(s for s in d[0]["series"] if s["label"] == f"run {run} F_env,n")
        pairs = zip(d[0]["x"], shown["lo"], shown["hi"], strict=True)
        got = {x: (lo, hi) for x, lo, hi in pairs if lo is not None}
        pairs = zip(env["t"], env["min"]["fenv_n"], env["max"]["fenv_n"], strict=True)
        want = {x: (lo, hi) for x, lo, hi in pairs if lo is not None}
        assert got.keys() == want.keys() and len(want) > 100, run
        for x, pair in want.items():
            assert got[x] == pytest.approx(pair), (run, x)
    assert page.evaluate("location.hash") == link.split(base + "/")[1]
    # Time from the run's start: x from 0; the address follows.
    page.select_option("#rp-x", "start")
    d = drawn_when(page, "d[0].xLabel === 't from start'")
    assert d[0]["x"][0] == pytest.approx(0.0, abs=1e-9) and d[0]["y"] is None
    assert "x=" not in page.evaluate("location.hash")
    # Any column on any plot: a third plot, its column changed to μ, with its band and the
    # speed plot's limit as on the live trends.
    page.click("#rp-add")
    d = drawn_when(page, "d.length === 3")
    third = page.locator("#run-plots .chart").nth(2)
    third.locator("details.col-pick summary").click()
    third.locator("input[data-col='mu']").check()
    third.locator("input[data-col='fenv_n']").uncheck()
    d = drawn_when(page, "d.length === 3 && d[2].title === 'μ'")
    bands = httpx.get(
        f"{base}/api/v1/safety/bands", params={"surface": "whiteboard"}, headers=viewer
    ).json()
    assert d[2]["guides"]["band"] == bands["mu"], d[2]["guides"]
    assert d[1]["guides"]["band"] == bands["forces"] and d[1]["guides"]["lines"], d[1]["guides"]
    assert page.evaluate("location.hash").endswith(f";mu&with={naive}"), page.evaluate(
        "location.hash"
    )
    # Zoom in x by a box across the first plot: the envelope of the narrower window.
    first = page.locator("#run-plots .chart").first
    over = first.locator(".u-over")
    over.scroll_into_view_if_needed()
    b = over.bounding_box()
    assert b is not None
    page.mouse.move(b["x"] + b["width"] * 0.30, b["y"] + 2)
    page.mouse.down()
    page.mouse.move(b["x"] + b["width"] * 0.40, b["y"] + b["height"] - 2, steps=6)
    page.mouse.up()
    v = page.evaluate(VIEW)
    assert v["range"] is not None and v["range"][1] - v["range"][0] < 0.2 * d[0]["x"][-1], v
    zoomed = drawn_when(page, f"d[0].x[0] >= {v['range'][0] - 1e-6}")
    assert zoomed[0]["x"][-1] <= v["range"][1] + 1e-6
    # Pan right by half the window; y zoom by a tall, narrow box, then back to auto.
    width = v["range"][1] - v["range"][0]
    first.locator("button[title='pan right by half the window']").click()
    page.wait_for_function(
        "x => Math.abs(window.__console.plotter.view.range[0] - x) < 1e-6",
        arg=v["range"][0] + width / 2,
    )
    page.mouse.move(b["x"] + b["width"] * 0.50, b["y"] + b["height"] * 0.2)
    page.mouse.down()
    page.mouse.move(b["x"] + b["width"] * 0.505, b["y"] + b["height"] * 0.6, steps=6)
    page.mouse.up()
    v = page.evaluate(VIEW)
    assert v["y"]["0"][0] < v["y"]["0"][1], v
    assert "y0=" in page.evaluate("location.hash")
    # The address, opened again: the same view.
    kept = page.evaluate("location.hash")
    page.reload()  # still signed in (the session's cookie): the page starts on the link's view
    page.wait_for_selector("#view-runs", state="visible")
    drawn_when(page, "d.length === 3")
    again = page.evaluate(VIEW)
    # (The address keeps 8 significant digits of the x range and 6 of a y range.)
    assert again["range"] == pytest.approx(v["range"], rel=1e-7)
    assert again["y"]["0"] == pytest.approx(v["y"]["0"], rel=1e-5)
    assert [p["cols"] for p in again["plots"]] == [p["cols"] for p in v["plots"]]
    assert again["with"] == [naive] and page.evaluate("location.hash") == kept
    page.locator("#rp-tools").scroll_into_view_if_needed()
    page.evaluate("document.getElementById('rp-tools').scrollIntoView({block: 'start'})")
    photograph(page, ARTIFACTS / "workspace-plots-1920x1080.png")
    # Another link followed in the same page, from another view: its run and view open.
    page.click(".tab[data-view=operate]")
    page.wait_for_selector("#view-runs", state="hidden")
    page.evaluate(f"location.hash = '#runs/{naive}?x=cycle&p=fenv_n'")
    page.wait_for_selector("#view-runs", state="visible")
    d = drawn_when(
        page, f"window.__console.plotter.view.run === {naive} && d.length === 1 && !d[0].y"
    )
    assert d[0]["xLabel"] == "cycle" and d[0]["title"] == "F_env,n", d[0]
    v = page.evaluate(VIEW)
    assert v["with"] == [] and v["range"] is None, v
    assert page.evaluate("location.hash") == f"#runs/{naive}?x=cycle&p=fenv_n"
    w.check()
    page.close()


def test_a_run_exports_as_csv_and_parquet_and_both_read_back(browser, cell, tmp_path) -> None:
    pa = pytest.importorskip("pyarrow.parquet")
    w = engineer_page(browser, cell)
    page = w.page
    run = cell["runs"]["expert"][1]
    page.click(".tab[data-view=runs]")
    page.click(f"button[data-open='{run}']")  # by selector: the table may redraw meanwhile
    title = "document.getElementById('run-title').textContent"
    page.wait_for_function(f"{title}.includes('Run {run}')")
    with page.expect_download() as got:
        page.click("#run-csv")
    csv_path = tmp_path / "run.csv"
    got.value.save_as(csv_path)
    with page.expect_download() as got:
        page.click("#run-parquet")
    pq_path = tmp_path / "run.parquet"
    got.value.save_as(pq_path)
    n = httpx.get(
        f"{cell['base']}/api/v1/runs/{run}", headers={"X-API-Key": cell["keys"]["viewer"]}
    ).json()["n_samples"]
    rows = list(csv.reader(io.StringIO(csv_path.read_text())))
    assert "fh_x" in rows[0] and len(rows) - 1 == n
    table = pa.read_table(pq_path)
    assert table.num_rows == n and "fenv_z" in table.column_names
    col = rows[0].index("fenv_z")
    assert float(rows[1][col]) == pytest.approx(table.column("fenv_z")[0].as_py(), abs=1e-5)
    w.check()
    page.close()


def test_training_from_the_page_progresses_to_its_end_and_shows_folds_and_fig_4_2(
    browser, cell
) -> None:
    w = engineer_page(browser, cell)
    page = w.page
    ids = cell["runs"]["expert"] + cell["runs"]["naive"]
    tick(page, ids)
    page.click(".tab[data-view=training]")
    assert str(len(ids)) in page.inner_text("#tr-picked")
    # The feature set: the server's default chosen, and what its model meets at activation said
    # before training; the thesis set's refusal, before anyone spends the training on it.
    eng = {"X-API-Key": cell["keys"]["engineer"]}
    sets = httpx.get(f"{cell['base']}/api/v1/feature-sets", headers=eng).json()
    default = next(f for f in sets if f["default"])
    page.wait_for_function(
        "n => document.getElementById('tr-features').options.length === n", arg=len(sets)
    )
    assert page.input_value("#tr-features") == default["name"]
    assert page.inner_text("#tr-features-note") == f"At activation: {default['activation']}."
    page.select_option("#tr-features", "thesis")
    assert "expect a refusal" in page.inner_text("#tr-features-note")
    page.select_option("#tr-features", default["name"])
    page.fill("#tr-epochs", "300")
    page.click("#tr-start")
    page.wait_for_function("document.getElementById('tr-msg').textContent.includes('started')")
    # Every value the bar shows from here on, as the page sets it (not sampled).
    page.evaluate(
        """(() => {
        const bar = document.getElementById('tr-progress');
        window.__bar = [bar.value];
        new MutationObserver(() => window.__bar.push(bar.value))
          .observe(bar, { attributes: true, attributeFilter: ['value'] });
    })()"""
    )
    page.wait_for_function(
        "document.getElementById('tr-progress-text').textContent.includes('completed')",
        timeout=600_000,  # 300 epochs per fold, on two cores that others may keep busy
    )
    seen = [float(v) for v in page.evaluate("window.__bar")]
    text = page.inner_text("#tr-progress-text")
    assert "completed" in text and "100 %" in text, text
    between = sorted(set(seen))
    assert any(0 < v < 1 for v in seen), f"the bar never moved between its ends: {between}"
    assert seen == sorted(seen), "the bar went backwards"
    # Per fold: one held-out run each, the model beside both baselines.
    page.wait_for_function(f"document.querySelectorAll('#tr-folds tbody tr').length === {len(ids)}")
    cells = page.eval_on_selector_all(
        "#tr-folds tbody tr", "rows => rows.map(r => [...r.cells].map(c => c.textContent.trim()))"
    )
    for fold in cells:
        assert fold[1].isdigit() and int(fold[1]) in ids, fold
        for rmse in fold[2:5]:
            assert len(rmse.split(" / ")) == 3 and all(float(x) >= 0 for x in rmse.split(" / "))
    page.wait_for_function(f"document.querySelectorAll('#tr-fig .uplot').length === {len(ids)}")
    assert "held-out trials" in page.inner_text("#tr-fig-note")
    shot(page, "training")
    w.check()
    page.close()


def twin(cell: dict[str, Any], model_id: int, model_rmse_n: float) -> int:
    """A stored copy of the model (its artifact and metadata) whose cross-validated force RMSE on
    the whiteboard is `model_rmse_n`: a model that beats both baselines, or neither."""
    engine = make_engine(Settings(data_dir=cell["data"]).db_url())
    try:
        with Session(engine) as s:
            m = s.get(ModelRow, model_id)
            assert m is not None
            meta = copy.deepcopy(m.meta)
            meta["metrics"]["cv_force"]["whiteboard"]["mlp"] = [model_rmse_n, 0.1]
            t = ModelRow(features=m.features, meta=meta, artifact=m.artifact)
            s.add(t)
            s.commit()
            s.refresh(t)
            return int(t.id or 0)
    finally:
        engine.dispose()


def test_a_model_is_activated_from_the_page_and_a_refused_one_says_why(browser, cell) -> None:
    base, keys = cell["base"], cell["keys"]
    eng = {"X-API-Key": keys["engineer"]}
    # A model without fed-back inputs, trained through the API on the whiteboard's demonstrations.
    r = httpx.post(
        f"{base}/api/v1/training-runs",
        headers=eng,
        json={"surfaces": ["whiteboard"], "features": "nocopy", "epochs": 40},
    )
    assert r.status_code == 202, r.text
    tr = poll(
        lambda: httpx.get(
            f"{base}/api/v1/training-runs/{r.json()['id']}", headers=eng, timeout=60
        ).json(),
        ended,
        600,
        "the training run has not ended",
    )
    assert tr["status"] == "completed", tr
    model = tr["model_id"]
    stored = httpx.get(f"{base}/api/v1/models/{model}", headers=eng).json()
    (wb,) = stored["baselines"]
    rmse = wb["rmse"]
    # Two copies of it, one below both baselines' force RMSE and one above both: the page's two
    # paths, whichever side of the baselines the trained model itself lies.
    low = min(rmse["constant"][0], rmse["replay"][0])
    high = max(rmse["constant"][0], rmse["replay"][0])
    good, bad = twin(cell, model, 0.5 * low), twin(cell, model, high + 1.0)
    w = engineer_page(browser, cell)
    page = w.page
    page.click(".tab[data-view=models]")
    # A locator, not a handle: the table is redrawn when the models or their decisions change.
    row = page.locator(f"#models-table tr[data-model='{model}']")
    row.wait_for()
    assert "n/a, no fed-back inputs" in row.inner_text()
    # Its inputs, and its cross-validated force RMSE beside the baselines', as the API has them.
    assert ", ".join(stored["inputs"]) in row.inner_text()
    text = row.inner_text()
    assert f"whiteboard: model {rmse['model'][0]:.2f} ± {rmse['model'][1]:.2f} N" in text, text
    for name in ("constant", "replay"):
        assert f"{name} {rmse[name][0]:.2f} ± {rmse[name][1]:.2f}" in text, text
    verdict = {0: "beats neither baseline", 2: "beats both baselines"}.get(len(wb["beats"]), "only")
    assert verdict in text and f"{wb['folds']} fold(s)" in text, text
    cv = stored["metrics"]["cv"]["whiteboard"]
    shown = " / ".join(f"{cv['mlp'][a][0]:.2f}" for a in "xyz")
    assert f"model x / y / z {shown} N" in text, text
    # Refused: the model was trained on the whiteboard, not on the other surface.
    page.select_option(f"select[data-surface-for='{model}']", cell["other"])
    page.click(f"button[data-activate='{model}']")
    page.wait_for_function("document.getElementById('md-msg').classList.contains('err')")
    refusal = page.inner_text("#md-msg")
    assert "409" in refusal and "not trained on" in refusal, refusal
    # The copy that beats both: accepted on the whiteboard, with the active model before, after.
    page.select_option(f"select[data-surface-for='{good}']", "whiteboard")
    page.click(f"button[data-activate='{good}']")
    page.wait_for_function("document.getElementById('md-msg').classList.contains('ok')")
    msg = page.inner_text("#md-msg")
    assert "Activation accepted" in msg and f"after model {good}" in msg, msg
    page.wait_for_function(
        f"document.querySelector(\"#models-table tr[data-model='{good}']\").textContent"
        ".includes('active: whiteboard')"
    )
    # The copy that beats neither: Activate asks for a reason inline, and nothing is sent
    # without one; with one it is activated, warned, and the reason is kept in the history.
    page.select_option(f"select[data-surface-for='{bad}']", "whiteboard")
    page.click(f"button[data-activate='{bad}']")
    form = page.locator(f"form[data-override-form='{bad}']")
    form.wait_for()
    assert "beats neither baseline" in form.inner_text()
    form.locator("button[type=submit]").click()
    page.wait_for_function(
        "document.getElementById('md-msg').textContent.includes('needs a written reason')"
    )
    form.locator("[name=reason]").fill("pad trial: compare with model 1")
    form.locator("button[type=submit]").click()
    page.wait_for_function("document.getElementById('md-msg').classList.contains('ok')")
    msg = page.inner_text("#md-msg")
    assert "Activation warned" in msg and f"before model {good}, after model {bad}" in msg, msg
    assert msg.count("pad trial: compare with model 1") == 1, msg
    page.select_option("#md-surface", "whiteboard")
    # Wait for the whiteboard's history itself: the other surface's "no model was ever
    # activated" also holds the word "activate", and under load it was still the table's text.
    page.wait_for_function(
        f"document.querySelector('#activations-table tbody').textContent.includes('model {bad}')"
    )
    who = page.inner_text("#activations-table tbody")
    assert f"model {good}" in who and "engineer" in who, who
    assert "overridden: pad trial: compare with model 1" in who, who
    history = httpx.get(f"{base}/api/v1/surfaces/whiteboard/activations", headers=eng).json()
    assert history[0]["model_id"] == bad
    assert history[0]["override_reason"] == "pad trial: compare with model 1"
    shot(page, "models")
    w.check(allowed=[(409, f"api/v1/models/{model}/activate")])
    page.close()


def test_an_expert_run_is_compared_with_a_naive_one(browser, cell, tmp_path) -> None:
    w = engineer_page(browser, cell)
    page = w.page
    expert, naive = cell["runs"]["expert"][0], cell["runs"]["naive"][0]
    tick(page, [expert, naive])
    page.click(".tab[data-view=analysis]")
    page.wait_for_function("document.querySelectorAll('#an-fig32b .uplot').length === 2")
    page.wait_for_function("document.querySelectorAll('#an-fig43 .uplot').length === 1")
    page.wait_for_function(
        "document.getElementById('an-map-b-title').textContent.includes('points')"
    )
    legend = page.inner_text("#chart-fig32b-max_fh_n")
    assert f"run {expert} expert" in legend and f"run {naive} naive" in legend, legend
    # The CSV is what the chart draws: a row per cycle, a column per run.
    with page.expect_download() as got:
        page.click("#chart-fig32b-max_fh_n button[data-export=csv]")
    path = tmp_path / "fig.csv"
    got.value.save_as(path)
    rows = list(csv.reader(io.StringIO(path.read_text())))
    assert len(rows) == 3 and len(rows[0]) == 3, rows
    api = httpx.get(
        f"{cell['base']}/api/v1/runs/{naive}", headers={"X-API-Key": cell["keys"]["viewer"]}
    ).json()
    assert float(rows[1][2]) == pytest.approx(api["cycle_stats"]["max_fh_n"][0])
    # The naive operator presses harder than the expert, as in the thesis's Fig. 3.2b.
    assert float(rows[1][2]) > float(rows[1][1])
    with page.expect_download() as got:
        page.click("#chart-fig43-fint button[data-export=png]")
    png = tmp_path / "fig.png"
    got.value.save_as(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    shot(page, "analysis")
    w.check()
    page.close()


def test_orders_and_events_are_listed(browser, cell) -> None:
    w = engineer_page(browser, cell)
    page = w.page
    page.click(".tab[data-view=events]")
    page.wait_for_function("document.querySelectorAll('#events-table tbody tr').length >= 8")
    assert "demonstration completed" in page.inner_text("#events-table")
    page.select_option("#ev-kind", "safety")
    page.wait_for_function(
        "!document.querySelector('#events-table').textContent.includes('demonstration completed')"
    )
    shot(page, "events")
    # A work order from the MES: its state and result appear in the table as the order ends.
    mes = {"X-API-Key": cell["keys"]["operator"]}
    r = httpx.post(
        f"{cell['base']}/api/v1/work-orders",
        headers=mes,
        json={"order_id": "WO-page-1", "surface": "whiteboard", "cycles": 1},
    )
    assert r.status_code in (201, 202), r.text
    order = poll(
        lambda: httpx.get(
            f"{cell['base']}/api/v1/work-orders/WO-page-1", headers=mes, timeout=60
        ).json(),
        lambda o: o["state"] not in ("waiting", "running"),
        600,
        "the work order has not ended",
    )
    page.click(".tab[data-view=orders]")
    # A locator, not a handle: the table is redrawn as it refreshes, and a handle goes stale.
    row = page.locator("#orders-table tr[data-order='WO-page-1']")
    row.wait_for()
    page.wait_for_function(
        "s => document.querySelector(\"#orders-table tr[data-order='WO-page-1']\")"
        ".textContent.includes(s)",
        arg=order["state"],
    )
    if order["state"] == "completed":
        assert "%" in row.inner_text()
    else:
        assert order["error"] and order["error"][:30] in row.inner_text()
    assert row.locator("button[data-cancel]").is_disabled()
    shot(page, "orders")
    w.check()
    page.close()
