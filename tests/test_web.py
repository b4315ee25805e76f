"""The ACC tuning page: checkpoint discovery, the cached runs behind it (equal to the library's simulate), and the
page itself in headless Chromium: the slider and the box move the plotted gap the way the knob should, the plot
answers a slider move fast, nothing is fetched off the machine, and bad input shows a message while the server
keeps serving."""

from __future__ import annotations

import os
import shutil
import statistics
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from editfollower.control.follower import Follower
from editfollower.control.sim.simulate import simulate
from editfollower.control.web.engine import (
    SYNTHETIC_SCENARIOS,
    WARMUP_S,
    Explorer,
    Style,
    Trace,
    check_psi,
    check_time_gap,
    checkpoint_labels,
    event_history,
    find_checkpoints,
    min_ttc,
    trace_summary,
)
from editfollower.core.errors import EditFollowerError
from editfollower.data.store import read_events, write_events
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, save_checkpoint
from tests.browser import headless_chromium, network_urls

# slider move to redrawn plot: the aim is 300 ms (measured and printed); the test only fails far beyond it, so a
# loaded CI machine does not fail it while a page that re-simulates on every move (seconds) still does
LATENCY_SANITY_MS = 1500.0
RUN_DIR = Path("runs/fhwa/benchmark/runs")  # the pipeline's layout, relative to a project directory


@pytest.fixture(scope="module")
def project(tmp_path_factory, knob_run) -> Path:
    """A project directory as the README's main command leaves it: runs/fhwa/.../seed0/edit_lstm_idm_headway
    (a headway Edit_LSTM_IDM trained on synthetic drivers, tests/test_knob_synthetic.py's recipe, so more
    discourtesy means a shorter gap), seed0/lstm (an untrained baseline) and seed1/edit_broken (a corrupt file);
    plus two event stores, one with two events and one empty."""
    root = tmp_path_factory.mktemp("project")
    trained, events, _ = knob_run  # tests/conftest.py: trained once per session
    shutil.copytree(trained, root / RUN_DIR / "seed0" / "edit_lstm_idm_headway")
    baseline = build_model(ModelConfig("lstm", hidden=8), Normalization.fit(make_windows(events[:8])))
    save_checkpoint(root / RUN_DIR / "seed0" / "lstm" / "model.pt", checkpoint_payload(baseline, {}, ""))
    broken = root / RUN_DIR / "seed1" / "edit_broken" / "model.pt"
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"PK\x03\x04 this is not a checkpoint" * 20)
    write_events(root / "events.parquet", events[:2])
    write_events(root / "empty.parquet", [])
    return root


def _paths(project: Path) -> tuple[Path, Path, Path]:
    seeds = project / RUN_DIR
    return (
        seeds / "seed0" / "edit_lstm_idm_headway" / "model.pt",
        seeds / "seed0" / "lstm" / "model.pt",
        seeds / "seed1" / "edit_broken" / "model.pt",
    )


def _sine(dt: float):
    return SYNTHETIC_SCENARIOS[0].build(dt)


# ---------------------------------------------------------------------------------------------------------------
# Without a browser


def test_find_checkpoints_prefers_the_headway_edit_lstm_idm(project: Path, tmp_path: Path) -> None:
    good, baseline, broken = _paths(project)
    assert find_checkpoints(None, cwd=project) == [good, broken, baseline]  # Edit_ runs first, seed0 first
    assert find_checkpoints(project / "runs/fhwa") == [good, broken, baseline]
    assert find_checkpoints(baseline) == [baseline]
    assert checkpoint_labels([good, broken, baseline]) == [
        "seed0/edit_lstm_idm_headway",
        "seed1/edit_broken",
        "seed0/lstm",
    ]
    # no runs/fhwa: the shipped reference models (tests/test_reference.py), an empty one: how to train
    assert find_checkpoints(None, cwd=tmp_path)[0].name == "edit_lstm_idm_headway.pt"
    (tmp_path / "runs" / "fhwa").mkdir(parents=True)
    with pytest.raises(EditFollowerError, match=r"no checkpoint \(model.pt\) under .*editfollower pipeline"):
        find_checkpoints(None, cwd=tmp_path)
    with pytest.raises(EditFollowerError, match="nope.pt: no such checkpoint file or run directory"):
        find_checkpoints(tmp_path / "nope.pt")


def test_cached_runs_equal_simulate_and_follow_the_knob(project: Path) -> None:
    good, baseline, broken = _paths(project)
    explorer = Explorer([good, baseline, broken])
    follower = Follower.load(good)
    on_grid = explorer.trace(0, "sine", 1.5)  # from the batched grid of every slider position
    off_grid = explorer.trace(0, "sine", 1.234)  # simulated alone
    for trace, factor in ((on_grid, 1.5), (off_grid, 1.234)):
        expected = simulate(follower, _sine(follower.dt), factors=[factor], warmup_s=WARMUP_S)
        np.testing.assert_allclose(trace.gap, expected.gap[0], atol=1e-4)
        np.testing.assert_allclose(trace.speed, expected.speed[0], atol=1e-4)
        assert trace.psi == pytest.approx(factor * follower.psi_median)
    assert explorer.trace(0, "sine", 1.5) is on_grid  # cached
    low, high = explorer.references(0, "sine")
    assert (low.factor, high.factor) == (0.5, 1.5)
    # a headway knob: more discourtesy, shorter gaps and time gaps
    current = explorer.trace(0, "sine", 1.0)
    assert np.nanmean(low.gap) > np.nanmean(current.gap) > np.nanmean(high.gap)
    assert trace_summary(low)["mean_time_gap_s"] > trace_summary(high)["mean_time_gap_s"]
    # a baseline has one run and no references; a corrupt checkpoint raises one error naming the file
    assert explorer.trace(1, "sine", None).factor is None and explorer.references(1, "sine") == []
    with pytest.raises(EditFollowerError, match="edit_broken"):
        explorer.trace(2, "sine", 1.0)


def test_the_style_of_a_recorded_event_is_its_drivers(project: Path) -> None:
    good, _, _ = _paths(project)
    events = read_events(project / "events.parquet")
    explorer = Explorer([good], events)
    follower = Follower.load(good)
    assert follower.anchor == "history"
    assert explorer.style(0, "sine") == Style(
        follower.psi_median,
        "the training median",
        "a synthetic scenario has no recorded driver: the training median",
    )
    event = explorer.scenarios["event:0"].event
    history = event_history(event, follower.dt, follower.history_steps)
    assert history.shape == (follower.history_steps, 4)
    np.testing.assert_allclose(
        history[:, 1],
        np.interp(
            np.arange(follower.history_steps) * follower.dt, np.arange(len(event.gap)) * event.dt, event.v_leader
        ),
    )
    follower.reset(history)
    style = explorer.style(0, "event:0")
    assert (
        style.psi == pytest.approx(float(follower.style_psi[0]), rel=1e-12)
        and style.source == "the recorded driver's style"
    )
    assert abs(style.psi / follower.psi_median - 1) > 1e-3  # the driver's own, not the median
    # the runs are at factors of that style, simulated as factors of the training median
    trace = explorer.trace(0, "event:0", 1.2)
    assert trace.factor == 1.2 and trace.psi == pytest.approx(1.2 * style.psi)
    expected = simulate(
        follower,
        explorer.profile("event:0", follower.dt),
        factors=[1.2 * style.psi / follower.psi_median],
        warmup_s=WARMUP_S,
    )
    np.testing.assert_allclose(trace.gap, expected.gap[0], atol=1e-4)
    assert [r.factor for r in explorer.references(0, "event:0")] == [0.5, 1.5]
    assert explorer.trace(0, "event:0", 1.234).psi == pytest.approx(1.234 * style.psi)  # off the grid


def test_check_time_gap_is_the_inverse_psi() -> None:
    assert check_time_gap(2.0, 0.5) == pytest.approx(1.0)  # psi 1 / 2 s = 0.5 1/s, x1 the style
    assert check_time_gap("1", 0.5) == pytest.approx(2.0)
    for bad in (0, -1, 0.6, 41, float("inf")):
        with pytest.raises(EditFollowerError, match=r"out of range: enter a value from 0.667 to 40 s .*× the driver"):
            check_time_gap(bad, 0.5, "the driver's style")
    with pytest.raises(EditFollowerError, match="enter the time gap as a number of seconds"):
        check_time_gap("soon", 0.5)


def test_check_psi_refuses_out_of_range_values() -> None:
    assert check_psi(0.75, 0.5, "1/s") == pytest.approx(1.5)
    assert check_psi("1.5", 0.5, "1/s") == pytest.approx(3.0)
    for bad in (0, -0.2, 1.51, float("inf")):
        with pytest.raises(EditFollowerError, match=r"out of range: enter a value from 0.025 to 1.5 1/s"):
            check_psi(bad, 0.5, "1/s")
    for bad in (None, "", "fast"):
        with pytest.raises(EditFollowerError, match=r"enter psi as a number \(in 1/s\)"):
            check_psi(bad, 0.5, "1/s")


def test_summary_numbers_of_a_known_run() -> None:
    n = 5
    gap = np.array([40.0, 36.0, 30.0, 30.0, 32.0])  # [m]
    speed = np.array([20.0, 22.0, 20.0, 18.0, 16.0])  # [m/s]
    lead = np.array([18.0, 18.0, 19.0, 18.0, 18.0])  # closing at 2, 4, 1, 0, -2 m/s
    trace = Trace(
        factor=1.0,
        psi=0.5,
        dt=0.1,
        lead_speed=lead,
        speed=speed,
        gap=gap,
        acceleration=np.zeros(n),
        command=np.zeros(n),
        intervened=np.array([False, True, True, False, False]),
        collided=np.zeros(n, dtype=bool),
        interventions={"acceleration": 0, "jerk": 2},
    )
    assert min_ttc(trace) == pytest.approx(9.0)  # 36 m / 4 m/s
    summary = trace_summary(trace)
    assert summary["mean_time_gap_s"] == pytest.approx(np.mean(gap / speed))
    assert summary["min_gap_m"] == 30.0 and summary["interventions"] == 2 and not summary["collided"]
    opening = Trace(**{**trace.__dict__, "lead_speed": speed + 1.0})
    assert min_ttc(opening) == 100.0  # no closing step: capped, "no conflict"


# ---------------------------------------------------------------------------------------------------------------
# In a browser


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    pytest.importorskip("dash", reason="dash is not installed (the [web] extra: pip install 'editfollower[web]')")
    browser = headless_chromium(tmp_path_factory.mktemp("chromium-profile"), "1400,1000")
    yield browser
    browser.quit()


def _wait(condition, timeout: float = 30.0, what: str = "the page"):
    """Poll ``condition()`` until it is truthy; return that value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


PLOTTED = """
const gd = document.querySelector('#graph .js-plotly-plot');
if (!gd || !gd.data || !gd.layout) return null;
return {meta: gd.layout.meta || null, title: gd.layout.title ? gd.layout.title.text : '',
        traces: gd.data.map(t => ({name: t.name, yaxis: t.yaxis, y: t.y}))};
"""

HOOKS = """
const gd = document.querySelector('#graph .js-plotly-plot');
window.__plots = []; window.__keys = [];
gd.on('plotly_afterplot', () => window.__plots.push({t: performance.now(), factor: gd.layout.meta.factor}));
document.addEventListener('keydown', () => window.__keys.push(performance.now()), true);
"""


def _plotted(driver) -> dict:
    return driver.execute_script(PLOTTED)


def _current_gap(plot: dict) -> np.ndarray:
    (trace,) = [t for t in plot["traces"] if t["yaxis"] == "y2" and t["name"] == "current request"]
    return np.array([np.nan if v is None else v for v in trace["y"]], dtype=float)


def _wait_factor(driver, factor: float, what: str) -> dict:
    def shown():
        plot = _plotted(driver)
        meta = plot and plot["meta"]
        return plot if meta and meta["factor"] is not None and abs(meta["factor"] - factor) < 1e-6 else None

    return _wait(shown, what=what)


def _type_psi(driver, text: str) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    box = driver.find_element(By.ID, "psi")
    box.send_keys(Keys.CONTROL, "a")
    box.send_keys(Keys.BACK_SPACE)
    box.send_keys(text, Keys.ENTER)


def _pick(driver, dropdown: str, text: str) -> None:
    """Choose the option of a Dash dropdown whose label contains ``text``."""
    from selenium.webdriver.common.by import By

    driver.find_element(By.ID, dropdown).click()
    option = _wait(
        lambda: [o for o in driver.find_elements(By.CSS_SELECTOR, "[role=option]") if text in o.text],
        what=f"option {text!r} of {dropdown}",
    )
    option[0].click()


def _text(driver, element_id: str) -> str:
    """The element's text, or "" while it is not on the page yet."""
    from selenium.webdriver.common.by import By

    found = driver.find_elements(By.ID, element_id)  # empty until Dash has rendered the layout
    return found[0].text if found else ""


def test_page_in_headless_chromium(project: Path, driver, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from editfollower.control.web import RunningServer, create_app

    good, _, _ = _paths(project)
    follower = Follower.load(good)
    median = follower.psi_median
    app = create_app(find_checkpoints(None, cwd=project), project / "events.parquet")
    server = RunningServer(app)
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    driver.execute_cdp_cmd("Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)})
    try:
        started = time.perf_counter()
        driver.get(server.url)
        first = _wait_factor(driver, 1.0, "the first plot")
        print(f"\nfirst plot {1000 * (time.perf_counter() - started):.0f} ms after the page was asked for")
        assert driver.title == "editfollower: ACC discourtesy tuning"
        assert first["title"] == "Edit_LSTM_IDM behind: Sine wave: 20 ± 3 m/s, period 20 s"
        names = {t["name"] for t in first["traces"]}
        references = {f"reference ψ ×{f:g} = {f * median:.3g} 1/s" for f in (0.5, 1.5)}
        assert names == {"lead vehicle", "current request", *references}
        assert [t["yaxis"] for t in first["traces"]].count("y2") == 3  # gap: current and both references
        assert "training median" in _text(driver, "psi-text") and "headway" in _text(driver, "psi-text")
        assert "a synthetic scenario has no recorded driver" in _text(driver, "psi-text")
        page = driver.find_element(By.TAG_NAME, "body").text
        assert "Discourtesy ψ, × the driver's style" in page  # the factor slider
        assert _text(driver, "psi-label") == "Time gap, absolute (Enter to apply)" and _text(driver, "psi-unit") == "s"
        rows = driver.find_elements(By.CSS_SELECTOR, "#summary-table tbody tr")
        assert [r.text.split()[0] for r in rows] == ["current", "reference", "reference"]

        # the slider, by keyboard: every press redraws the plot; time each from the key to the redraw
        driver.execute_script(HOOKS)
        thumb = driver.find_element(By.CSS_SELECTOR, "#factor [role=slider]")
        latencies = []
        for i in range(1, 7):
            factor = round(1.0 + 0.05 * i, 2)
            thumb.send_keys(Keys.ARROW_RIGHT)
            plot = _wait(
                lambda f=factor, n=i: driver.execute_script(
                    "const p = window.__plots.filter(e => Math.abs(e.factor - arguments[0]) < 1e-6);"
                    "return p.length && window.__keys.length >= arguments[1] ? p[0].t - window.__keys[arguments[1] - 1]"
                    " : null",
                    f,
                    n,
                ),
                timeout=10,
                what=f"the plot at ψ ×{factor}",
            )
            latencies.append(plot)
        print("slider move to redrawn plot [ms]:", ", ".join(f"{x:.0f}" for x in latencies))
        print(f"median {statistics.median(latencies):.0f} ms, max {max(latencies):.0f} ms")
        assert statistics.median(latencies) < LATENCY_SANITY_MS
        after_slider = _wait_factor(driver, 1.3, "the plot at ×1.30")
        assert np.nanmean(_current_gap(after_slider)) < np.nanmean(_current_gap(first)) - 1.0  # closer following
        # a headway model's box holds the time gap [s], psi = 1 / time gap
        box = float(driver.find_element(By.ID, "psi").get_attribute("value"))
        assert box == pytest.approx(1 / (1.3 * median), 1e-3)

        # the box: a time gap between slider positions; the plot is the library's simulate for it
        seconds = round(1 / (0.7 * median), 3)
        typed_factor = 1 / (seconds * median)
        _type_psi(driver, f"{seconds}")
        typed = _wait_factor(driver, typed_factor, "the plot at the typed time gap")
        gap = _current_gap(typed)
        expected = simulate(follower, _sine(follower.dt), factors=[typed_factor], warmup_s=WARMUP_S).gap[0]
        np.testing.assert_allclose(gap, np.round(expected, 3), atol=2e-3)
        assert np.nanmean(gap) > np.nanmean(_current_gap(first)) + 1.0  # less discourtesy, longer gap
        assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(typed_factor, abs=1e-6)

        # the screenshot, at full height
        height = driver.execute_script("return document.documentElement.scrollHeight")
        driver.set_window_size(1400, min(height + 150, 3000))
        shot = tmp_path / "web.png"
        assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 30_000
        if os.environ.get("EDITFOLLOWER_WEB_SCREENSHOT"):  # to look at it by hand
            shutil.copy(shot, "/tmp/web_look.png")

        # an out-of-range time gap: a message, the plot keeps the last valid request
        for bad, says in (("0", "out of range"), (f"{1 / (3.5 * median):.4f}", "out of range"), ("fast", "a number")):
            _type_psi(driver, bad)
            message = _wait(
                lambda s=says: s in _text(driver, "psi-message") and _text(driver, "psi-message"),
                10,
                f"the message for {bad!r}",
            )
            assert ("training median" in message) == (says == "out of range")
            assert _plotted(driver)["meta"]["factor"] == pytest.approx(typed_factor)
        _type_psi(driver, f"{1 / median:.6f}")
        _wait_factor(driver, 1 / (round(1 / median, 6) * median), "the plot back at the median")
        assert _text(driver, "psi-message") == ""

        # the CSV: the current run and both references, one row per step
        driver.find_element(By.ID, "download-button").click()
        csv = _wait(lambda: [p for p in downloads.glob("*.csv")], 15, "the CSV download")[0]
        frame = pd.read_csv(csv)
        assert csv.name.startswith("seed0_edit_lstm_idm_headway_sine_psi_x1.00")
        assert {"time_s", "speed_mps", "gap_m", "time_gap_s", "acceleration_mps2", "psi"} <= set(frame.columns)
        assert frame.groupby("run").size().to_dict() == {"current": 600, "reference x0.5": 600, "reference x1.5": 600}

        # a recorded event as the scenario
        _pick(driver, "scenario", "Recorded:")
        _wait(lambda: "behind: Recorded: " in (_plotted(driver) or {}).get("title", ""), 20, "the event scenario")
        assert "estimated from this event's recorded history" in _text(driver, "psi-text")

        # a corrupt checkpoint: a message naming it; the server goes on serving the others
        _pick(driver, "model", "seed1/edit_broken")
        status = _wait(lambda: _text(driver, "status"), 15, "the checkpoint message")
        assert "Cannot load this model" in status and "edit_broken" in status
        _pick(driver, "model", "seed0/lstm")  # a baseline: one run, no knob
        _wait(lambda: "baseline" in _text(driver, "psi-text"), 20, "the baseline")
        root = driver.find_element(By.CSS_SELECTOR, "#factor .dash-slider-root")
        assert root.get_attribute("aria-disabled") == "true" and not driver.find_element(By.ID, "psi").is_enabled()
        assert _text(driver, "status") == ""

        # nothing was fetched from anywhere but this server
        local = (server.url, "data:", "blob:", "about:")
        resources = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
        assert any("plotly.min.js" in r for r in resources)
        assert [r for r in resources if not r.startswith(local)] == []
        urls = network_urls(driver)
        assert server.url in urls  # the log does record the page's requests
        assert [u for u in urls if not u.startswith(local)] == []
    finally:
        server.stop()
        driver.set_window_size(1400, 1000)


def test_bad_store_and_checkpoint_leave_a_message(project: Path, driver, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    from editfollower.control.web import RunningServer, create_app

    _, _, broken = _paths(project)
    app = create_app([broken], project / "empty.parquet")
    server = RunningServer(app)
    try:
        driver.get(server.url)
        status = _wait(lambda: _text(driver, "status"), 20, "the checkpoint message")
        assert "Cannot load this model" in status and str(broken) in status
        notices = [n.text for n in driver.find_elements(By.CLASS_NAME, "notice")]
        assert notices == [
            f"{project / 'empty.parquet'}: the event store holds no events; recorded scenarios are unavailable."
        ]
        with urllib.request.urlopen(server.url, timeout=10) as response:  # still serving
            assert response.status == 200
    finally:
        server.stop()
    corrupt = tmp_path / "corrupt.parquet"
    corrupt.write_bytes(b"PAR1 not really")
    layout = create_app([broken], corrupt).server.test_client().get("/_dash-layout")
    assert layout.status_code == 200
    assert "Event store not loaded" in layout.get_data(as_text=True) and "corrupt.parquet" in layout.get_data(
        as_text=True
    )
