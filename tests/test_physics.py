"""Physics: IDM golden values and guards, the spacing update, and driving behaviour in the closed loop."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from editfollower.core.physics import (
    ACCEL_LIMIT,
    COOLNESS,
    EQUILIBRIUM_SPEED_RATIO_MAX,
    IDM_BOUNDS,
    IDM_DEFAULTS,
    IDMParams,
    cah_acceleration,
    idm_acceleration,
    idm_equilibrium_gap,
    mean_square_jerk,
    rollout,
    spacing_update,
)
from editfollower.models.base import ModelConfig

PARAMS = {"v0": 30.0, "T": 1.5, "a": 1.0, "b": 1.5, "delta": 4.0, "s0": 2.0}


def params(**override) -> IDMParams:
    values = {**PARAMS, **override}
    return IDMParams(**{k: torch.tensor(v, dtype=torch.float64) for k, v in values.items()})


def t(x) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float64)


def test_idm_golden_values():
    # s* = 2 + 20 * 1.5 + 20 * 2 / (2 sqrt(1 * 1.5)) = 48.3299 m
    s_star = 2 + 30 + 40 / (2 * math.sqrt(1.5))
    expected = 1.0 * (1 - (20 / 30) ** 4 - (s_star / 30) ** 2)  # = 1 - 0.1975309 - 2.5953137
    assert expected == pytest.approx(-1.7928445, abs=1e-6)
    assert idm_acceleration(t(30.0), t(20.0), t(18.0), params()).item() == pytest.approx(expected, rel=1e-12)
    # free road: a (1 - (v / v0)^delta)
    assert idm_acceleration(t(1e6), t(15.0), t(15.0), params()).item() == pytest.approx(0.9375, abs=1e-6)
    # at the desired speed on a free road: no acceleration
    assert idm_acceleration(t(1e7), t(30.0), t(30.0), params()).item() == pytest.approx(0.0, abs=1e-6)
    # a fast-opening gap (leader 15 m/s faster) cannot lower s* below s0: v T + v dv / (2 sqrt(ab)) < 0 -> 0
    opening = idm_acceleration(t(40.0), t(10.0), t(25.0), params()).item()
    assert opening == pytest.approx(1 - (10 / 30) ** 4 - (2 / 40) ** 2, rel=1e-12)


def test_idm_guards_never_give_nan():
    extreme = params(delta=10.0, v0=1.0)
    gap = t([-5.0, 0.0, 1e-9, 1e9])
    v = t([-3.0, 100.0, 0.0, 60.0])
    out = idm_acceleration(gap, v, t([0.0, 0.0, 50.0, 0.0]), extreme)
    assert torch.isfinite(out).all() and (out.abs() <= ACCEL_LIMIT).all()


@settings(max_examples=200, deadline=None)
@given(
    gap=st.floats(-1e6, 1e6),
    v=st.floats(-100, 200),
    v_leader=st.floats(-100, 200),
    raw=st.lists(st.floats(-50, 50), min_size=6, max_size=6),
)
def test_idm_is_finite_for_any_finite_input(gap, v, v_leader, raw):
    p = IDMParams.from_raw(torch.tensor(raw, dtype=torch.float64))
    for value, (lo, hi) in zip(p.as_dict().values(), IDM_BOUNDS.values(), strict=True):
        assert lo <= value.item() <= hi
    for coolness in (0.0, COOLNESS):
        out = idm_acceleration(t(gap), t(v), t(v_leader), p, coolness)
        assert math.isfinite(out.item()) and abs(out.item()) <= ACCEL_LIMIT


def test_acc_model_eases_off_where_the_gap_is_short_but_harmless():
    # 15 m at 25 m/s behind a leader 1 m/s faster: IDM (s* = 29.3 m) brakes at 3.3 m/s^2; nothing closes in, so
    # the CAH asks for no braking and the ACC model eases off at about b (1.5 m/s^2)
    plain = idm_acceleration(t(15.0), t(25.0), t(26.0), params()).item()
    acc = idm_acceleration(t(15.0), t(25.0), t(26.0), params(), COOLNESS).item()
    assert cah_acceleration(t(15.0), t(25.0), t(26.0)).item() == 0.0
    assert plain == pytest.approx(1 - (25 / 30) ** 4 - ((2 + 37.5 - 25 / (2 * math.sqrt(1.5))) / 15) ** 2)
    assert plain < -3.0
    expected = (1 - COOLNESS) * plain + COOLNESS * 1.5 * math.tanh(plain / 1.5)
    assert acc == pytest.approx(expected, rel=1e-12)
    assert -1.55 < acc < -1.4


def test_acc_model_brakes_at_least_as_the_cah_needs_when_closing_in():
    # 10 m/s faster than the leader at 25 m: the CAH needs 2 m/s^2; IDM brakes harder and the blend stays harder
    closing = idm_acceleration(t(25.0), t(20.0), t(10.0), params(), COOLNESS).item()
    assert cah_acceleration(t(25.0), t(20.0), t(10.0)).item() == pytest.approx(-2.0)
    assert closing < -2.0
    # where IDM brakes less than the CAH deceleration (or accelerates), the ACC model is IDM
    for gap, v, v_leader in ((200.0, 20.0, 20.0), (60.0, 20.0, 19.0)):
        plain = idm_acceleration(t(gap), t(v), t(v_leader), params()).item()
        assert plain >= cah_acceleration(t(gap), t(v), t(v_leader)).item()
        assert idm_acceleration(t(gap), t(v), t(v_leader), params(), COOLNESS).item() == plain


def test_acc_model_is_smooth_where_the_blend_starts():
    # value and slope meet IDM's where a_idm = a_cah: the acceleration along the gap has no kink
    gap = torch.linspace(20.0, 80.0, 20001, dtype=torch.float64)
    acc = idm_acceleration(gap, t(20.0), t(17.0), params(), COOLNESS)
    gap_at = torch.nonzero(idm_acceleration(gap, t(20.0), t(17.0), params()) >= cah_acceleration(gap, t(20.0), t(17.0)))
    assert 0 < gap_at[0].item() < len(gap) - 1  # the switch lies inside the range
    slope = torch.diff(acc) / torch.diff(gap)
    assert torch.diff(slope).abs().max().item() < 1e-3


def test_the_acc_model_is_an_option_and_plain_idm_the_default():
    saved = ModelConfig("idm").to_dict()
    assert ModelConfig("idm").coolness == 0.0
    del saved["cah"]  # a checkpoint from before the option drove the plain IDM and still does
    assert ModelConfig(**saved).coolness == 0.0
    assert ModelConfig(**ModelConfig("lstm_idm", cah=True).to_dict()).coolness == COOLNESS


def test_raw_round_trip():
    raw = IDMParams.raw_from_values(PARAMS)
    back = IDMParams.from_raw(raw.double())
    for name, value in PARAMS.items():
        assert getattr(back, name).item() == pytest.approx(value, rel=1e-5)


def test_spacing_update_is_the_trapezoid():
    # dv goes 2 -> -1 m/s over 0.1 s: the gap grows by 0.1 * (2 - 1) / 2
    assert spacing_update(t(10.0), t(2.0), t(-1.0), 0.1).item() == pytest.approx(10.05)


class IDMPolicy:
    def __init__(self, p: IDMParams) -> None:
        self.p = p

    def begin(self, history, psi):
        return None

    def step(self, state, observation):
        gap, v_leader, v = observation[:, 0], observation[:, 1], observation[:, 2]
        return idm_acceleration(gap, v, v_leader, self.p), state


def _history(gap, v_leader, v, steps=40):
    row = torch.tensor([[gap, v_leader, v, v_leader - v]], dtype=torch.float64)
    return row.repeat(steps, 1).unsqueeze(0)  # (1, H, 4)


def test_idm_stops_s0_short_of_a_stopped_leader_and_never_collides():
    history = _history(gap=60.0, v_leader=0.0, v=20.0)
    leader = torch.zeros(1, 900, dtype=torch.float64)  # 90 s of a stopped leader
    out = rollout(IDMPolicy(params()), history, leader, 0.1)
    assert out.gap.min().item() > 0
    assert out.speed[0, -1].item() == pytest.approx(0.0, abs=1e-3)
    assert out.gap[0, -1].item() == pytest.approx(PARAMS["s0"], abs=0.3)
    assert (out.speed >= 0).all()


def test_idm_settles_at_its_equilibrium_gap_behind_a_steady_leader():
    # equilibrium of IDM behind a leader at v: s = (s0 + v T) / sqrt(1 - (v / v0)^delta)
    v = 20.0
    expected = (2 + v * 1.5) / math.sqrt(1 - (v / 30) ** 4)
    assert float(idm_equilibrium_gap(t(v), params())) == pytest.approx(expected, rel=1e-12)
    out = rollout(IDMPolicy(params()), _history(gap=50.0, v_leader=v, v=v), torch.full((1, 1200), v).double(), 0.1)
    assert out.gap[0, -1].item() == pytest.approx(expected, rel=1e-3)
    assert out.speed[0, -1].item() == pytest.approx(v, rel=1e-4)


def test_idm_equilibrium_gap_known_numbers_its_cap_and_its_shape():
    # the IDM's acceleration is 0 there, behind a leader at the same speed
    assert float(idm_equilibrium_gap(20.0)) == pytest.approx(34.405, abs=1e-3)  # IDM_DEFAULTS: (2 + 30) / sqrt(...)
    v = t([0.0, 10.0, 20.0])
    gap = idm_equilibrium_gap(v, params())
    assert gap.shape == (3,) and float(gap[0]) == 2.0
    assert idm_acceleration(gap, v, v, params()).abs().max() < 1e-9
    # at and beyond the cap on v / v0 the gap stops growing (finite at the desired speed and above)
    v0 = IDM_DEFAULTS["v0"]
    capped = (IDM_DEFAULTS["s0"] + v0 * IDM_DEFAULTS["T"]) / math.sqrt(1 - EQUILIBRIUM_SPEED_RATIO_MAX**4)
    assert float(idm_equilibrium_gap(v0)) == pytest.approx(capped, rel=1e-12)
    assert float(idm_equilibrium_gap(v0 * EQUILIBRIUM_SPEED_RATIO_MAX)) < capped


def test_rollout_gradients_reach_the_parameters_through_every_step():
    raw = IDMParams.raw_from_values(PARAMS).double().requires_grad_()
    policy = IDMPolicy(IDMParams.from_raw(raw))
    leader = 20 + torch.sin(torch.linspace(0, 6, 110, dtype=torch.float64)).unsqueeze(0)
    out = rollout(policy, _history(gap=30.0, v_leader=20.0, v=20.0), leader, 0.1)
    out.gap[0, -1].backward()
    assert torch.isfinite(raw.grad).all() and raw.grad.abs().sum() > 0


def test_mean_square_jerk_known_numbers_and_mask():
    """dt 0.5 s: accelerations 0, 1, 1, 0 give jerks 2, 0, -2 -> mean square 8/3; masking the last sample leaves
    the steps 2, 0 -> 2; a row with one valid sample has no step and gives 0."""
    acceleration = torch.tensor([[0.0, 1.0, 1.0, 0.0]] * 3)
    mask = torch.tensor([[True] * 4, [True, True, True, False], [True, False, False, False]])
    assert mean_square_jerk(acceleration, mask, 0.5).tolist() == pytest.approx([8 / 3, 2.0, 0.0])
