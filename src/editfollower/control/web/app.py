"""The interactive ACC tuning page (Dash): pick a model and a lead-vehicle scenario, move the discourtesy knob, and
watch the follower's speed, gap, time gap and acceleration next to the 0.5x and 1.5x references.

Everything is served from this machine: Dash serves its JavaScript (React, the renderer, plotly.js) from the
installed packages (``serve_locally=True``, the default), the figure asks for no MathJax, the page loads no web
fonts, stylesheets or analytics, and dev tools (which would ask plotly.com for the newest version) stay off.

One server callback answers every control, so a slider move costs one round trip: it reads the slider (a factor
of the driver's style: estimated from a recorded event's history, the training median for a synthetic scenario;
the page says which) or the box (an absolute psi; for the headway metric a time gap [s]), writes the other one
back, and redraws. Bad input never stops the
server: a checkpoint that is missing or corrupt, an event store that cannot be read or is empty, or a psi out of
range shows a message on the page.
"""

from __future__ import annotations

import logging
import re
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from editfollower.control.web.engine import (
    FACTOR_MAX,
    FACTOR_MIN,
    FACTOR_STEP,
    METRIC_HELP,
    REFERENCE_FACTORS,
    SYNTHETIC_SCENARIOS,
    TTC_CAP_S,
    Explorer,
    LoadedModel,
    Style,
    Trace,
    check_psi,
    check_time_gap,
    find_checkpoints,
    trace_summary,
    trajectory_frame,
)
from editfollower.control.web.figure import GRAPH_CONFIG, empty_figure, trajectory_figure
from editfollower.core.errors import EditFollowerError, MissingDependencyError
from editfollower.core.types import Event

try:
    import dash
    from dash import Input, Output, State, ctx, dcc, html, no_update
except ImportError as error:  # pragma: no cover - exercised only without the extra
    raise MissingDependencyError(
        "the web page needs Dash: pip install 'editfollower[web]' (or pip install dash==4.5.0)"
    ) from error

log = logging.getLogger(__name__)

TITLE = "editfollower: ACC discourtesy tuning"
ERROR_STYLE = {"color": "#a4161a", "fontWeight": "bold", "margin": "6px 0"}
NOTE_STYLE = {"color": "#555555", "fontSize": "13px", "margin": "4px 0"}
CELL_STYLE = {"padding": "4px 10px", "borderBottom": "1px solid #dddddd", "textAlign": "right"}


def _format_psi(value: float) -> str:
    """psi rounded to 4 significant digits for the box."""
    return f"{value:.4g}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_").lower() or "run"


# -- layout ---------------------------------------------------------------------------------------------------


def _layout(explorer: Explorer, notices: Sequence[str]) -> Any:
    models = [{"label": label, "value": i} for i, label in enumerate(explorer.labels)]
    scenarios = [{"label": s.label, "value": s.key} for s in explorer.scenarios.values()]
    marks = {f: {"label": f"×{f:g}"} for f in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)}
    label = {"fontWeight": "bold", "display": "block", "margin": "12px 0 4px"}
    controls = html.Div(
        [
            html.Label("Model", htmlFor="model", style=label),
            dcc.Dropdown(id="model", options=models, value=0 if models else None, clearable=False),
            html.Label("Lead-vehicle scenario", htmlFor="scenario", style=label),
            dcc.Dropdown(id="scenario", options=scenarios, value=SYNTHETIC_SCENARIOS[0].key, clearable=False),
            html.Label("Discourtesy ψ, × the driver's style", htmlFor="factor", style=label),
            dcc.Slider(
                id="factor",
                min=FACTOR_MIN,
                max=FACTOR_MAX,
                step=FACTOR_STEP,
                value=1.0,
                marks=marks,
                updatemode="drag",
                allow_direct_input=False,
            ),
            html.Label("Absolute ψ (Enter to apply)", id="psi-label", htmlFor="psi", style=label),
            # text, not number: a number box drops what it cannot parse without a word, and Dash 4's +/- buttons
            # would step psi by 1 (out of range for most metrics); the callback parses and explains instead
            dcc.Input(id="psi", type="text", inputMode="decimal", debounce=True, style={"width": "120px"}),
            html.Span(id="psi-unit", style={"marginLeft": "6px"}),
            html.Div(id="psi-message", role="alert", style=ERROR_STYLE),
            html.Div(id="psi-text", style={"margin": "8px 0", "fontSize": "14px"}),
            html.Div(
                f"Dashed: references at ψ ×{REFERENCE_FACTORS[0]:g} and ×{REFERENCE_FACTORS[1]:g}.",
                style=NOTE_STYLE,
            ),
            html.Hr(),
            html.Div(id="summary"),
            html.Button("Download trajectory (CSV)", id="download-button", style={"marginTop": "12px"}),
            dcc.Download(id="download"),
            dcc.Store(id="current"),
        ],
        style={"flex": "0 0 380px", "paddingRight": "18px"},
    )
    plot = html.Div(
        [
            html.Div(id="status", role="alert", style=ERROR_STYLE),
            dcc.Graph(id="graph", figure=empty_figure("loading..."), config=GRAPH_CONFIG, mathjax=False),
        ],
        style={"flex": "1 1 auto", "minWidth": "0"},
    )
    return html.Div(
        [
            html.H2(TITLE, style={"margin": "4px 0 8px"}),
            html.Div([html.Div(n, className="notice", role="alert", style=ERROR_STYLE) for n in notices]),
            html.Div([controls, plot], style={"display": "flex", "alignItems": "flex-start"}),
        ],
        style={"fontFamily": "Arial, Helvetica, sans-serif", "margin": "8px 16px"},
    )


def _summary_table(rows: Sequence[tuple[str, Trace]], unit: str) -> Any:
    """The summary numbers of each run, current first."""

    def number(value: float | None, digits: int = 2) -> str:
        return "n/a" if value is None else f"{value:.{digits}f}"

    header = [
        "run",
        f"ψ [{unit}]" if unit else "ψ",
        "mean time gap [s]",
        "min gap [m]",
        "min TTC [s]",
        "safety-filter steps",
    ]
    body = []
    for name, trace in rows:
        s = trace_summary(trace)
        ttc = s["min_ttc_s"]
        by = ", ".join(f"{k} {v}" for k, v in s["interventions_by_constraint"].items() if v)
        cells = [
            name,
            number(s["psi"], 3),
            number(s["mean_time_gap_s"]),
            number(s["min_gap_m"], 1),
            "none" if ttc >= TTC_CAP_S else f"{ttc:.1f}",
            f"{s['interventions']}",
        ]
        if s["collided"]:
            cells[0] += " — COLLISION"
        tips = ["", "", "", "", "", by or "no intervention"]  # per-constraint counts on hover
        body.append(
            html.Tr(
                [
                    html.Td(c, title=tip or None, style={**CELL_STYLE, "textAlign": "left" if j == 0 else "right"})
                    for j, (c, tip) in enumerate(zip(cells, tips, strict=True))
                ]
            )
        )
    return html.Table(
        [html.Thead(html.Tr([html.Th(h, style=CELL_STYLE) for h in header])), html.Tbody(body)],
        id="summary-table",
        style={"borderCollapse": "collapse", "fontSize": "13px"},
    )


# -- the app --------------------------------------------------------------------------------------------------


def _read_store(
    events_store: Path | None, read_events: Callable[[str], Sequence[Event]] | None
) -> tuple[list[Event], list[str]]:
    """Events of the store and notices for the page (the store is optional: its errors are shown, not raised)."""
    if events_store is None:
        return [], []
    try:
        if read_events is not None:
            events = list(read_events(str(events_store)))
        else:
            from editfollower.data.store import read_events as read_store

            events = read_store(events_store)
    except (EditFollowerError, OSError, ValueError) as error:  # a reader passed in may raise its own kinds
        return [], [f"Event store not loaded: {error}. Recorded scenarios are unavailable."]
    if not events:
        return [], [f"{events_store}: the event store holds no events; recorded scenarios are unavailable."]
    return events, []


def create_app(
    checkpoints: Sequence[Path],
    events_store: Path | None = None,
    *,
    read_events: Callable[[str], Sequence[Event]] | None = None,
    explorer: Explorer | None = None,
) -> dash.Dash:
    """The tuning page as a Dash app (not started: see :func:`serve`, or run ``app.server`` with any WSGI server).

    Args:
        checkpoints: the models offered, the first one shown (see
            :func:`~editfollower.control.web.engine.find_checkpoints`); each is loaded when first picked, and one that
            is
            missing or corrupt shows its error on the page.
        events_store: an event store (``.parquet``) whose events are offered as recorded scenarios; None for the
            synthetic scenarios only. A store that cannot be read, or is empty, is reported on the page.
        read_events: how to read ``events_store`` (default: the Parquet event store reader); the CLI may pass one
            that also understands ``bundled``.
        explorer: the simulation back end (default: built from ``checkpoints`` and the store's events).
    """
    events, notices = _read_store(None if events_store is None else Path(events_store), read_events)
    explorer = explorer or Explorer(checkpoints, events)
    if not explorer.checkpoints:
        notices.append("No checkpoint to show: train one with `editfollower pipeline --out runs/fhwa`.")
    app = dash.Dash(
        __name__,
        title=TITLE,
        update_title=None,  # no "Updating..." flicker in the tab title on every slider move
        serve_locally=True,
        assets_ignore=".*",  # no stylesheets or scripts from an assets folder
    )
    app.layout = _layout(explorer, notices)
    app.explorer = explorer  # type: ignore[attr-defined]  # for tests and embedding
    _register_callbacks(app, explorer)
    return app


@dataclass(frozen=True)
class _View:
    """What the main callback returns, in its Output order."""

    figure: Any = no_update
    summary: Any = no_update
    status: Any = no_update
    psi: Any = no_update
    factor: Any = no_update
    psi_text: Any = no_update
    psi_message: Any = no_update
    disabled: Any = no_update
    psi_unit: Any = no_update
    psi_label: Any = no_update
    current: Any = no_update

    def values(self) -> tuple[Any, ...]:
        return (
            self.figure,
            self.summary,
            self.status,
            self.psi,
            self.factor,
            self.psi_text,
            self.psi_message,
            self.disabled,
            self.disabled,
            self.psi_unit,
            self.psi_label,
            self.current,
        )


def _register_callbacks(app: dash.Dash, explorer: Explorer) -> None:
    @app.callback(
        Output("graph", "figure"),
        Output("summary", "children"),
        Output("status", "children"),
        Output("psi", "value"),
        Output("factor", "value"),
        Output("psi-text", "children"),
        Output("psi-message", "children"),
        Output("factor", "disabled"),
        Output("psi", "disabled"),
        Output("psi-unit", "children"),
        Output("psi-label", "children"),
        Output("current", "data"),
        Input("factor", "value"),
        Input("psi", "value"),
        Input("model", "value"),
        Input("scenario", "value"),
    )
    def update(factor: float | None, psi: Any, model_index: int | None, scenario: str | None) -> tuple[Any, ...]:
        return _update(explorer, ctx.triggered_id, factor, psi, model_index, scenario).values()

    @app.callback(
        Output("download", "data"),
        Input("download-button", "n_clicks"),
        State("current", "data"),
        prevent_initial_call=True,
    )
    def download(_clicks: int | None, current: dict[str, Any] | None) -> Any:
        if not current:
            return no_update
        return _download(explorer, current)


def _update(
    explorer: Explorer, trigger: Any, factor: float | None, psi: Any, model_index: int | None, scenario: str | None
) -> _View:
    """The page after one control changed (``trigger`` its id; None on the first load)."""
    if model_index is None:
        return _View(figure=empty_figure("no model"), summary=[], status="No model to show.", disabled=True)
    try:
        model = explorer.model(int(model_index))
    except Exception as error:  # a corrupt checkpoint may fail anywhere in torch: say so, keep serving
        log.warning("cannot load model %s: %s", model_index, error)
        return _View(
            figure=empty_figure("this checkpoint cannot be loaded"),
            summary=[],
            status=f"Cannot load this model: {error}",
            psi_text="",
            psi_message="",
            disabled=True,
            current=None,
        )
    key = scenario or SYNTHETIC_SCENARIOS[0].key
    view: dict[str, Any] = {"status": "", "psi_message": "", "disabled": not model.conditioned}
    try:
        style = explorer.style(int(model_index), key)
        request = _request(view, model, style, trigger, factor, psi)
        current = explorer.trace(int(model_index), key, request)
        references = explorer.references(int(model_index), key)
    except _Refused as error:
        return _View(psi_message=str(error))  # the plot keeps the last valid request
    except Exception as error:
        log.warning("simulation failed: %s", error)
        view["status"] = f"Simulation failed: {error}"
        return _View(figure=empty_figure("simulation failed"), summary=[], current=None, **view)
    rows = [("current" if current.factor is None else f"current ×{current.factor:.2f}", current)]
    rows += [(f"reference ×{r.factor:g}", r) for r in references]
    scenario_label = explorer.scenarios[key].label if key in explorer.scenarios else key
    figure = trajectory_figure(
        current,
        references,
        unit=model.unit,
        title=f"{model.name} behind: {scenario_label}",
    )
    return _View(
        figure=figure,
        summary=_summary_table(rows, model.unit),
        current={"model": int(model_index), "scenario": key, "factor": request},
        **view,
    )


class _Refused(EditFollowerError):
    """A typed request the page refuses (its message is shown under the box)."""


def _request(view: dict[str, Any], model: LoadedModel, style: Style | None, trigger: Any, factor: Any, psi: Any) -> Any:
    """The request as a factor of ``style`` (None for a baseline), from the slider or the box (``trigger``),
    filling ``view`` with the other control's value, the box's label and unit, and the words under them.

    Raises:
        _Refused: a typed value out of range or not a number.
    """
    if style is None:
        view.update(psi=None, psi_unit="", psi_text=f"{model.name} is a baseline: it has no discourtesy knob.")
        return None
    headway = model.metric == "headway"  # the box takes a time gap [s]: psi = 1 / time gap
    if trigger == "psi":
        try:
            request = (
                check_time_gap(psi, style.psi, style.source)
                if headway
                else check_psi(psi, style.psi, model.unit, style.source)
            )
        except EditFollowerError as error:
            raise _Refused(str(error)) from None
        view["factor"] = request
    else:
        request = float(factor) if factor is not None else 1.0
        value = request * style.psi
        view["psi"] = _format_psi(1.0 / value if headway else value)
    value = request * style.psi
    view["psi_unit"] = "s" if headway else model.unit
    view["psi_label"] = "Time gap, absolute (Enter to apply)" if headway else "Absolute ψ (Enter to apply)"
    time_gap = f" (time gap {1.0 / value:.3g} s)" if headway else ""
    view["psi_text"] = (
        f"ψ = {value:.4g} {model.unit}{time_gap} = ×{request:.2f} the driver's style ({style.psi:.4g} "
        f"{model.unit}: {style.why}); {model.metric} metric: {METRIC_HELP.get(model.metric or '', '')}."
    )
    return request


def _download(explorer: Explorer, current: dict[str, Any]) -> dict[str, Any]:
    """The CSV of the current run and its references (one row per run x step, a ``run`` column)."""
    index, key, factor = int(current["model"]), str(current["scenario"]), current["factor"]
    trace = explorer.trace(index, key, factor)
    runs = [("current", trace)] + [(f"reference x{r.factor:g}", r) for r in explorer.references(index, key)]
    frame = trajectory_frame(runs)
    name = explorer.labels[index] if index < len(explorer.labels) else "model"
    factor_text = "baseline" if factor is None else f"psi_x{factor:.2f}"
    filename = f"{_slug(name)}_{_slug(key)}_{factor_text}.csv"
    return {"content": frame.to_csv(index=False, float_format="%.6g"), "filename": filename, "type": "text/csv"}


# -- serving --------------------------------------------------------------------------------------------------


def _make_server(app: dash.Dash, host: str, port: int) -> Any:
    """A threaded WSGI server for ``app`` that logs errors but not every request (a slider move is a request)."""
    from werkzeug.serving import WSGIRequestHandler, make_server

    class QuietHandler(WSGIRequestHandler):
        def log_request(self, code: int | str = "-", size: int | str = "-") -> None:
            if str(code).startswith(("4", "5")):
                super().log_request(code, size)

    return make_server(host, port, app.server, threaded=True, request_handler=QuietHandler)


class RunningServer:
    """A page served from a background thread (tests, notebooks): ``url``, and ``stop()``."""

    def __init__(self, app: dash.Dash, host: str = "127.0.0.1", port: int = 0) -> None:
        self._server = _make_server(app, host, port)
        self.host, self.port = host, int(self._server.server_port)
        self.url = f"http://{host}:{self.port}/"
        self._thread = threading.Thread(target=self._server.serve_forever, name="editfollower-web", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and wait for the thread."""
        self._server.shutdown()
        self._thread.join(timeout=10)


def serve(
    checkpoint: str | Path | None = None,
    port: int = 8050,
    host: str = "127.0.0.1",
    *,
    events_store: str | Path | None = None,
    read_events: Callable[[str], Sequence[Event]] | None = None,
    cwd: str | Path | None = None,
) -> None:
    """Serve the tuning page until interrupted (Ctrl+C).

    Args:
        checkpoint: a ``.pt`` file, a run directory (every ``model.pt`` below it is offered), or None: the run
            directory of the README's main command (``runs/fhwa``, relative to ``cwd``), the Edit_LSTM_IDM
            headway model first.
        port: TCP port. host: interface to bind (default 127.0.0.1: this machine only).
        events_store: an event store whose events are offered as recorded scenarios (optional).
        read_events: how to read it (see :func:`create_app`).
        cwd: where ``runs/fhwa`` is looked for (default: the current directory).

    Raises:
        EditFollowerError: no checkpoint found (the message says how to train one) or the path does not exist.
    """
    paths = find_checkpoints(checkpoint, cwd)
    app = create_app(paths, None if events_store is None else Path(events_store), read_events=read_events)
    try:
        server = _make_server(app, host, int(port))
    except OSError as error:
        raise EditFollowerError(f"cannot serve on {host}:{port} ({error.strerror or error}); try --port") from None
    shown = f"[{host}]" if ":" in host else host
    print(f"editfollower: {len(paths)} model(s), first {paths[0]}", file=sys.stderr)
    print(f"editfollower: serving http://{shown}:{server.server_port}/ (Ctrl+C to stop)", file=sys.stderr)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
