"""IDM and Edit_IDM (IDM whose six raw parameters are affine in the standardized request, relative to the style
the history shows): an untrained Edit_IDM is IDM at every request, at the observed style it is the fitted IDM
whatever its slopes, gradients reach its slopes, checkpoints of both round-trip (a plain IDM checkpoint holds
what it always held, an Edit_IDM config older than the relative map loads with the absolute one), and a short
fit on synthetic drivers makes the time gap fall as the headway request rises."""

from __future__ import annotations

import pytest
import torch

from editfollower.config import RunConfig
from editfollower.core.discourtesy import METRICS
from editfollower.core.physics import IDM_BOUNDS, IDM_DEFAULTS
from editfollower.data.synthetic import idm_population
from editfollower.data.windows import Normalization, make_windows
from editfollower.models import ModelConfig, build_model
from editfollower.models.checkpoint import checkpoint_payload, dataset_fingerprint, load_checkpoint, save_checkpoint
from editfollower.models.idm import DESCRIBE_FACTORS, IDM_LR_MULTIPLIER, IDMFollower
from editfollower.training.train import TrainConfig, train, training_loss


@pytest.fixture(scope="module")
def population():
    """32 synthetic IDM drivers of random aggressiveness (20 s each) and their windows."""
    events, _ = idm_population(32, duration_s=20.0, seed=2)
    return events, make_windows(events)


@pytest.fixture(scope="module")
def normalization(population):
    return Normalization.fit(population[1])


def _edit_idm(normalization: Normalization, metric: str = "headway") -> IDMFollower:
    model = build_model(ModelConfig("idm", conditioned=True, metric=metric), normalization)
    assert isinstance(model, IDMFollower) and model.config.display_name == "Edit_IDM"
    return model


@pytest.mark.parametrize("metric", METRICS)
def test_untrained_edit_idm_is_idm_at_every_request(population, normalization, metric):
    _, windows = population
    idm = build_model(ModelConfig("idm"), normalization)
    edit = _edit_idm(normalization, metric)
    requests = windows.psi[metric] * torch.linspace(0.01, 100.0, len(windows))  # far outside training, too
    with torch.no_grad():
        plain = idm(windows.history, windows.leader_speed, windows.dt)
        asked = edit(windows.history, windows.leader_speed, windows.dt, requests)
    for name in ("speed", "gap", "acceleration", "command"):
        assert torch.equal(getattr(plain, name), getattr(asked, name)), name
    assert edit.describe()["T_at_0.5x"] == edit.describe()["T"] == pytest.approx(IDM_DEFAULTS["T"])


def test_edit_idm_needs_a_request_and_steers_the_parameters(population, normalization):
    edit = _edit_idm(normalization)
    with pytest.raises(ValueError, match="Edit_IDM needs a requested psi"):
        edit.begin(population[1].history, None)
    with torch.no_grad():
        edit.slope[1] = -1.0  # T falls as the standardized request rises
    psi_median = normalization.psi_median["headway"]
    with pytest.raises(ValueError, match="Edit_IDM needs the psi its history shows"):
        edit.params(torch.tensor([psi_median]))
    with torch.no_grad():
        params = edit.params(torch.tensor([0.5, 1.0, 1.5]) * psi_median, torch.full((3,), psi_median))
    assert params.T.shape == (3,) and bool((params.T.diff() < 0).all())
    assert bool((params.v0 == params.v0[0]).all())  # the other slopes are still zero
    assert float(params.T.min()) > IDM_BOUNDS["T"][0] and float(params.T.max()) < IDM_BOUNDS["T"][1]


def test_relative_edit_idm_is_the_fitted_idm_at_the_observed_style_and_moves_every_driver_alike(
    population, normalization
):
    _, windows = population
    edit = _edit_idm(normalization)
    with torch.no_grad():
        edit.raw.add_(0.2)
        edit.slope.copy_(torch.linspace(-0.8, 0.6, len(IDM_BOUNDS)))
        observed = edit.observed_psi(windows.history)
        assert observed.shape == (len(windows),) and bool((observed > 0).all())
        assert bool((observed.max() > 1.2 * observed.min()).item())  # the drivers differ
        own = edit.begin(windows.history, observed).idm_params
        twice = edit.begin(windows.history, 2.0 * observed).idm_params
    fitted = edit.params(torch.ones(1), torch.ones(1)).as_dict()  # the request equals the observed style
    for name in IDM_BOUNDS:
        assert torch.allclose(own.as_dict()[name], fitted[name].expand(len(windows)), rtol=1e-6), name
        moved = twice.as_dict()[name]
        assert torch.allclose(moved, moved[0].expand_as(moved), rtol=1e-5), name  # the same move for every driver
    assert float(twice.T[0]) < float(own.T[0])  # slope of T < 0: a larger request, a shorter desired time gap


def test_absolute_edit_idm_and_older_configs(population, normalization, tmp_path):
    events, windows = population
    absolute = build_model(ModelConfig("idm", conditioned=True, metric="headway", request="absolute"), normalization)
    with torch.no_grad():
        absolute.slope[1] = -1.0
        median = normalization.psi_median["headway"]
        a = absolute.begin(windows.history, torch.full((len(windows),), median)).idm_params
    assert torch.allclose(a.T, a.T[0].expand_as(a.T))  # one absolute request: one parameter set, whatever the history
    assert absolute.observed_psi(windows.history) is None
    with pytest.raises(ValueError, match="request must be one of relative, absolute"):
        ModelConfig("idm", conditioned=True, metric="headway", request="sideways")
    stored = absolute.config.to_dict()
    del stored["request"]  # what an Edit_IDM checkpoint of before the option holds
    assert ModelConfig.from_dict(stored).request == "absolute"
    assert ModelConfig.from_dict({**stored, "idm_request": "relative"}).request == "relative"  # its earlier name
    assert ModelConfig.from_dict({"name": "idm"}).request == "relative"  # plain IDM never reads it
    payload = checkpoint_payload(absolute, {}, dataset_fingerprint(events))
    del payload["run_config"]["model"]["request"]
    loaded = load_checkpoint(save_checkpoint(tmp_path / "old.pt", payload)).model
    with torch.no_grad():
        b = loaded.begin(windows.history, torch.full((len(windows),), median)).idm_params
    assert loaded.config.request == "absolute" and torch.equal(a.T, b.T)


def test_gradients_reach_the_slopes_and_they_learn_at_the_idm_rate(population, normalization):
    _, windows = population
    edit = _edit_idm(normalization)
    config = TrainConfig(extra_requests=2)
    terms = training_loss(edit, windows, config, torch.Generator().manual_seed(0))
    terms.total.backward()
    assert edit.slope.grad is not None and bool(edit.slope.grad.isfinite().all())
    assert float(edit.slope.grad.abs().max()) > 0
    assert float(terms.courtesy_extra.detach()) > 0  # the courtesy terms of an Edit_ model apply to Edit_IDM
    (group,) = edit.parameter_groups(1e-3)
    assert group["lr"] == pytest.approx(1e-3 * IDM_LR_MULTIPLIER)
    assert {id(p) for p in group["params"]} == {id(edit.raw), id(edit.slope)}


def test_checkpoints_of_idm_and_edit_idm_round_trip(population, normalization, tmp_path):
    events, windows = population
    fingerprint = dataset_fingerprint(events)
    idm = build_model(ModelConfig("idm"), normalization)
    # what a plain IDM checkpoint has always held: no slope, so older files load unchanged
    assert set(idm.state_dict()) == {"raw", "state_mean", "state_std", "psi_mean", "psi_std"}
    edit = _edit_idm(normalization)
    with torch.no_grad():
        edit.raw.add_(0.1)
        edit.slope.copy_(torch.linspace(-0.5, 0.5, len(IDM_BOUNDS)))
    for name, model in (("idm", idm), ("edit", edit)):
        path = save_checkpoint(tmp_path / f"{name}.pt", checkpoint_payload(model, {}, fingerprint))
        loaded = load_checkpoint(path).model
        assert loaded.config == model.config and loaded.describe() == model.describe()
        psi = windows.psi["headway"] if model.config.conditioned else None
        with torch.no_grad():
            a = model(windows.history, windows.leader_speed, windows.dt, psi)
            b = loaded(windows.history, windows.leader_speed, windows.dt, psi)
        assert torch.equal(a.gap, b.gap) and torch.equal(a.speed, b.speed)


def test_describe_reports_the_fitted_function(normalization):
    edit = _edit_idm(normalization)
    with torch.no_grad():
        edit.slope.copy_(torch.linspace(-0.5, 0.5, len(IDM_BOUNDS)))
    described = edit.describe()
    median = normalization.psi_median["headway"]
    assert described["psi_median"] == median
    with torch.no_grad():
        at = edit.params(torch.tensor([f * median for f in DESCRIBE_FACTORS]), torch.full((3,), median))
        raw0, w = edit.raw.tolist(), edit.slope.tolist()
    for i, name in enumerate(IDM_BOUNDS):
        assert described[f"{name}_raw0"] == pytest.approx(raw0[i]) and described[f"{name}_w"] == pytest.approx(w[i])
        values = getattr(at, name).tolist()
        assert [described[f"{name}_at_0.5x"], described[name], described[f"{name}_at_1.5x"]] == values
    plain = build_model(ModelConfig("idm"), normalization).describe()
    assert plain == pytest.approx(IDM_DEFAULTS)


def test_a_short_fit_shortens_the_time_gap_as_the_headway_request_rises(population, tmp_path):
    events, _ = population
    config = TrainConfig(epochs=4, batch_size=32, patience=100, seed=0, extra_requests=2, selection="loss")
    train(RunConfig(ModelConfig("idm", conditioned=True, metric="headway"), config), events, tmp_path, progress=False)
    described = load_checkpoint(tmp_path / "last.pt").model.describe()
    assert described["T_w"] < 0  # more headway discourtesy (v / gap) asks for a shorter desired time gap
    assert described["T_at_1.5x"] < described["T"] < described["T_at_0.5x"]
