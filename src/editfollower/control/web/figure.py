"""The page's plot as a plain plotly.js figure dict (no plotly Python objects: building those validates every
property, too slow to redo on every slider move): four panels sharing the time axis, speed, gap, time gap and
acceleration, with the current request drawn thick and the 0.5x / 1.5x references thin and dashed.

Time is sent as ``x0``/``dx`` rather than arrays, and values rounded to 1 mm or 1 mm/s, which keeps an update
small. The time-gap panel shows :attr:`~editfollower.control.web.engine.Trace.time_gap` (the project's one time gap).
``layout.meta`` carries the request (factor, psi) so a browser test can tell when the plot shows a new one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from editfollower.control.web.engine import Trace

CURRENT_COLOR = "#1f3f8f"  # dark blue
REFERENCE_COLORS = {0.5: "#2a9d4b", 1.5: "#e0701a"}  # courteous green, discourteous orange
LEAD_COLOR = "#444444"
PANELS = (  # (trace attribute, axis title)
    ("speed", "speed [m/s]"),
    ("gap", "gap [m]"),
    ("time_gap", "time gap [s]"),
    ("acceleration", "acceleration [m/s²]"),
)
FIGURE_HEIGHT = 860  # [px]
MAX_TIME_GAP_SHOWN = 10.0  # [s] the time-gap axis stops here (it diverges as the speed nears 0)

#: plotly.js config: no logo, no MathJax, nothing fetched from a CDN (the default is all local already).
GRAPH_CONFIG: dict[str, Any] = {"displaylogo": False, "typesetMath": False, "responsive": True}


def _values(x: np.ndarray) -> list[float | None]:
    """(T,) floats as a JSON-ready list, rounded to 3 decimals, NaN as None (a gap in the line)."""
    rounded = np.round(np.asarray(x, dtype=np.float64), 3)
    return [None if not np.isfinite(v) else float(v) for v in rounded]


def run_label(trace: Trace, unit: str, *, current: bool) -> str:
    """Legend text of a run: ``current request`` (the same at every psi: a legend that changes with the slider
    costs a redraw of the legend on every move), ``reference ψ ×0.5 = 0.247 1/s``."""
    if trace.factor is None:
        return "follower (baseline, no knob)"
    if current:
        return "current request"
    return f"reference ψ ×{trace.factor:g} = {trace.psi:.3g} {unit}"


def trajectory_figure(
    current: Trace,
    references: Sequence[Trace] = (),
    *,
    unit: str = "",
    title: str = "",
) -> dict[str, Any]:
    """The figure dict (``data``, ``layout``) of one request and its references.

    Args:
        current: the requested run. references: the 0.5x and 1.5x runs (empty for a baseline).
        unit: psi's unit, for the legend. title: the plot title.
    """
    n_panels = len(PANELS)
    gap_between = 0.035
    height = (1.0 - gap_between * (n_panels - 1)) / n_panels
    data: list[dict[str, Any]] = []
    runs = [(r, False) for r in references] + [(current, True)]
    for row, (attribute, _) in enumerate(PANELS):
        axis = "" if row == 0 else str(row + 1)
        if attribute == "speed":
            data.append(_line(current.lead_speed, current.dt, axis, "lead vehicle", LEAD_COLOR, 1.3, "dot", True))
        for trace, is_current in runs:
            color = CURRENT_COLOR if is_current else REFERENCE_COLORS.get(round(trace.factor or 0, 2), "#888888")
            data.append(
                _line(
                    getattr(trace, attribute),
                    trace.dt,
                    axis,
                    run_label(trace, unit, current=is_current),
                    color,
                    2.6 if is_current else 1.3,
                    "solid" if is_current else "dash",
                    row == 0,
                )
            )
        if attribute == "gap" and (marker := _collision_marker(current)) is not None:
            data.append(marker)
    layout: dict[str, Any] = {
        "height": FIGURE_HEIGHT,
        "margin": {"l": 70, "r": 20, "t": 90 if title else 60, "b": 50},
        "font": {"family": "Arial, Helvetica, sans-serif", "size": 13},
        "legend": {"orientation": "h", "x": 0.0, "y": 1.0, "yanchor": "bottom", "font": {"size": 12}},
        "hovermode": "x unified",
        "uirevision": "keep",  # zoom survives updates
        "paper_bgcolor": "white",
        "plot_bgcolor": "white",
        "meta": {"factor": current.factor, "psi": current.psi},
    }
    if title:
        layout["title"] = {"text": title, "x": 0.01, "xanchor": "left", "y": 0.995, "yanchor": "top"}
    for row, (attribute, axis_title) in enumerate(PANELS):
        suffix = "" if row == 0 else str(row + 1)
        top = 1.0 - row * (height + gap_between)
        layout[f"yaxis{suffix}"] = {
            "title": {"text": axis_title},
            "domain": [max(0.0, top - height), top],
            "anchor": "x",
            "gridcolor": "#e5e5e5",
            "zerolinecolor": "#bbbbbb",
        }
        if attribute == "time_gap":
            # from the references alone (the widest span), so the axis holds still while the slider moves
            layout[f"yaxis{suffix}"]["range"] = [0.0, _time_gap_top(list(references) or [current])]
    layout["xaxis"] = {
        "title": {"text": "time [s]"},
        "anchor": "y4",
        "gridcolor": "#e5e5e5",
        "range": [0.0, (len(current.gap) - 1) * current.dt],
    }
    return {"data": data, "layout": layout}


def _line(
    y: np.ndarray, dt: float, axis: str, name: str, color: str, width: float, dash: str, legend: bool
) -> dict[str, Any]:
    return {
        "type": "scatter",
        "mode": "lines",
        "x0": 0.0,
        "dx": dt,
        "y": _values(y),
        "xaxis": "x",
        "yaxis": f"y{axis}",
        "name": name,
        "legendgroup": name,
        "showlegend": legend,
        "line": {"color": color, "width": width, "dash": dash},
        "hovertemplate": "%{y:.2f}",
    }


def _collision_marker(trace: Trace) -> dict[str, Any] | None:
    """A cross on the gap panel (the second) where ``trace`` first collides; None without a collision."""
    crash = np.flatnonzero(trace.collided)
    if not crash.size:
        return None
    return {
        "type": "scatter",
        "mode": "markers",
        "x": [int(crash[0]) * trace.dt],
        "y": [0.0],
        "xaxis": "x",
        "yaxis": "y2",
        "name": "collision",
        "marker": {"symbol": "x", "size": 14, "color": "#d62728"},
        "showlegend": True,
    }


def _time_gap_top(traces: Sequence[Trace]) -> float:
    """Upper end of the time-gap axis [s]: the 99th percentile of what is shown, plus 15 %, at most 10 s."""
    values = np.concatenate([t.time_gap[np.isfinite(t.time_gap)] for t in traces])
    if not values.size:
        return MAX_TIME_GAP_SHOWN
    return float(min(np.percentile(values, 99) * 1.15 + 0.1, MAX_TIME_GAP_SHOWN))


def empty_figure(message: str) -> dict[str, Any]:
    """A blank figure that says why there is no plot."""
    return {
        "data": [],
        "layout": {
            "height": 300,
            "xaxis": {"visible": False},
            "yaxis": {"visible": False},
            "annotations": [
                {"text": message, "showarrow": False, "xref": "paper", "yref": "paper", "x": 0.5, "y": 0.5}
            ],
            "paper_bgcolor": "white",
            "plot_bgcolor": "white",
            "meta": {"factor": None, "psi": None},
        },
    }
