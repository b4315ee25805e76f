"""The names a person reads, written once: the architectures' display names and the evaluation figures' labels.

Kept free of torch (like :mod:`editfollower.experiments.tables` and :mod:`editfollower.evaluation.knob`), so that the
report of a
finished run, which reads only records, starts without it; :attr:`editfollower.models.base.ModelConfig.
display_name` reads its names here.
"""

from __future__ import annotations

#: Registry name -> the table name of the architecture (the paper's), in table order.
ARCHITECTURES: dict[str, str] = {"idm": "IDM", "lstm": "LSTM", "lstm_idm": "LSTM_IDM", "transformer": "Transformer"}


def display_name(name: str, conditioned: bool) -> str:
    """The display name of a model: the table name of architecture ``name`` (:data:`ARCHITECTURES`; an unknown
    name as it is), ``Edit_`` before it for the conditioned variant (``Edit_IDM``, ``Edit_LSTM_IDM``...)."""
    base = ARCHITECTURES.get(name, name)
    return f"Edit_{base}" if conditioned else base


#: Figures of one set of rollouts (:func:`editfollower.evaluation.metrics.accuracy_and_safety`), in print order, with
#: their
#: labels and units.
FIGURES: dict[str, str] = {
    "spacing_mse": "Spacing MSE [m^2]",
    "speed_mse": "Speed MSE [(m/s)^2]",
    "courtesy_mse": "Courtesy MSE [psi^2]",
    "courtesy_correlation": "Courtesy Metric Correlation",
    "collision_rate": "Collision rate",
    "min_ttc_s": "Min TTC [s]",
    "time_gap_mean_s": "Time gap mean [s]",
    "time_gap_p5_s": "Time gap 5th pct [s]",
    "rms_jerk": "RMS jerk [m/s^3]",
}

#: Controllability figures of an Edit_ model (:meth:`editfollower.evaluation.metrics.Sweep.summary`), with their labels.
CONTROL_FIGURES: dict[str, str] = {
    "sweep_spearman": "Sweep Spearman",
    "wrong_way_fraction": "Wrong-way fraction",
    "flat_fraction": "Flat fraction",
    "behaved_ratio": "Behaved psi ratio 1.5x/0.5x",
    "time_gap_change_s": "Time-gap change 0.5x->1.5x [s]",
    "time_gap_monotone": "Time gap monotone",
    "requested_behaved_correlation": "Requested/behaved correlation",
    "sweep_rms_jerk_max": "Max RMS jerk over the sweep [m/s^3]",
    "sweep_collision_rate_max": "Max collision rate over the sweep",
}


def run_label(name: str, metric: str | None) -> str:
    """A benchmark run's label: ``LSTM_IDM`` for a baseline (``metric`` None), ``Edit_LSTM_IDM (headway)``."""
    label = display_name(name, metric is not None)
    return label if metric is None else f"{label} ({metric})"


def run_id(name: str, metric: str | None, seed: int) -> str:
    """A benchmark run's directory under ``OUT/runs``: ``seed0/lstm`` or ``seed0/edit_lstm_headway``."""
    leaf = name if metric is None else f"edit_{name}_{metric}"
    return f"seed{seed}/{leaf}"
