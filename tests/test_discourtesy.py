"""Discourtesy metrics: hand-computed golden values, masks, batching, gradients."""

import math

import pytest
import torch

from editfollower.core.discourtesy import METRICS, NOISE_REFERENCE, PAPER_CLIP, discourtesy

V = torch.tensor([10.0, 12.0, 11.0, 13.0], dtype=torch.float64)  # [m/s], dt = 1 s
GAP = torch.tensor([20.0, 30.0, 22.0, 13.0], dtype=torch.float64)  # [m]


def test_speed_golden():
    # mean 11.5, population variance 1.25
    assert discourtesy(V, 1.0, "speed").item() == pytest.approx(math.sqrt(1.25) / 11.5, rel=1e-7)


def test_acceleration_golden():
    # a = [2, -1, 2]; |a| = [2, 1, 2]: mean 5/3, std sqrt(2/9)
    assert discourtesy(V, 1.0, "acceleration").item() == pytest.approx(math.sqrt(2 / 9) / (5 / 3), rel=1e-6)
    # dt = 0.5 s doubles every acceleration: the ratio is unchanged
    assert discourtesy(V, 0.5, "acceleration").item() == pytest.approx(math.sqrt(2) / 5, rel=1e-6)


def test_jerk_golden():
    # j = [-3, 3]; |j| constant: std is sqrt(1e-8)
    assert discourtesy(V, 1.0, "jerk").item() == pytest.approx(1e-4 / 3, rel=1e-6)
    v = torch.tensor([0.0, 1.0, 3.0, 4.0, 4.0], dtype=torch.float64)  # a = [1, 2, 1, 0], j = [1, -1, -1]
    assert discourtesy(v, 1.0, "jerk").item() == pytest.approx(1e-4, rel=1e-3)
    v = torch.tensor([0.0, 1.0, 3.0, 6.0, 7.0], dtype=torch.float64)  # a = [1, 2, 3, 1], j = [1, 1, -2]
    # |j| = [1, 1, 2]: mean 4/3, std sqrt(2/9)
    assert discourtesy(v, 1.0, "jerk").item() == pytest.approx(math.sqrt(2 / 9) / (4 / 3), rel=1e-6)


def test_paper_mode_is_signed_and_clipped():
    # a = [2, -1, 2]: mean 1, std sqrt(2)
    assert discourtesy(V, 1.0, "acceleration", mode="paper").item() == pytest.approx(math.sqrt(2), rel=1e-6)
    # j = [-3, 3]: mean 0 -> floored at 1e-3, 3 / 1e-3 = 3000 -> clipped
    assert discourtesy(V, 1.0, "jerk", mode="paper").item() == PAPER_CLIP
    decelerating = torch.tensor([10.0, 9.0, 7.0, 6.0], dtype=torch.float64)  # a = [-1, -2, -1]
    expected = math.sqrt(2 / 9) / (-4 / 3)
    assert discourtesy(decelerating, 1.0, "acceleration", mode="paper").item() == pytest.approx(expected, rel=1e-6)


def test_headway_golden_ignores_slow_samples():
    # v / gap = [0.5, 0.4, 0.5, 1.0] -> 0.6 [1/s]
    assert discourtesy(V, 1.0, "headway", gap=GAP).item() == pytest.approx(0.6)
    v = torch.cat([V, torch.tensor([0.5], dtype=torch.float64)])  # 0.5 m/s is below 1 m/s: not counted
    gap = torch.cat([GAP, torch.tensor([0.01], dtype=torch.float64)])
    assert discourtesy(v, 1.0, "headway", gap=gap).item() == pytest.approx(0.6)
    with pytest.raises(ValueError, match="gap"):
        discourtesy(V, 1.0, "headway")


def test_closer_following_raises_headway_psi():
    assert discourtesy(V, 1.0, "headway", gap=GAP / 2) > discourtesy(V, 1.0, "headway", gap=GAP)


@pytest.mark.parametrize("metric", METRICS)
def test_mask_ignores_padding(metric):
    padded = torch.cat([V, torch.tensor([99.0, -5.0, 0.0], dtype=torch.float64)])
    gap = torch.cat([GAP, torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64)])
    mask = torch.tensor([True] * 4 + [False] * 3)
    got = discourtesy(padded, 1.0, metric, gap=gap, mask=mask)
    assert got.item() == pytest.approx(discourtesy(V, 1.0, metric, gap=GAP).item(), rel=1e-9)


@pytest.mark.parametrize("metric", METRICS)
def test_batched_shapes_match_single(metric):
    gen = torch.Generator().manual_seed(0)
    v = 20 + torch.randn(2, 3, 50, generator=gen, dtype=torch.float64)
    gap = 30 + torch.randn(2, 3, 50, generator=gen, dtype=torch.float64)
    batched = discourtesy(v, 0.1, metric, gap=gap)
    assert batched.shape == (2, 3)
    assert batched[1, 2].item() == pytest.approx(discourtesy(v[1, 2], 0.1, metric, gap=gap[1, 2]).item())


@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("mode", ["magnitude", "paper"])
def test_gradients_are_finite_and_correct(metric, mode):
    gen = torch.Generator().manual_seed(1)
    v = (15 + torch.randn(2, 12, generator=gen, dtype=torch.float64)).requires_grad_()
    gap = (25 + torch.randn(2, 12, generator=gen, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda v, g: discourtesy(v, 0.1, metric, gap=g, mode=mode), (v, gap))
    constant = torch.full((12,), 20.0, dtype=torch.float64, requires_grad=True)
    discourtesy(constant, 0.1, metric, gap=torch.full((12,), 30.0, dtype=torch.float64)).backward()
    assert torch.isfinite(constant.grad).all()


def test_gaussian_noise_reference():
    gen = torch.Generator().manual_seed(2)
    noise = torch.randn(200_000, generator=gen, dtype=torch.float64)
    speed = 20 + torch.cumsum(noise, 0) * 0.01  # a = diff(v) / dt is Gaussian
    assert discourtesy(speed, 0.1, "acceleration").item() == pytest.approx(NOISE_REFERENCE, abs=0.01)


def test_smoothing_is_a_masked_centred_moving_average():
    from editfollower.core.discourtesy import smooth_speed

    line = torch.linspace(10, 20, 30, dtype=torch.float64)
    torch.testing.assert_close(smooth_speed(line, torch.ones(30, dtype=torch.bool), 5)[2:-2], line[2:-2])
    v = torch.tensor([1.0, 2.0, 3.0, 10.0, 50.0], dtype=torch.float64)
    mask = torch.tensor([True, True, True, True, False])  # the padded 50 must not leak in; edges use what exists
    expected = torch.tensor([1.5, 2.0, 5.0, 6.5], dtype=torch.float64)
    torch.testing.assert_close(smooth_speed(v, mask, 3)[:4], expected)
    # the label uses the smoothed series: same value as computing the metric on it directly
    smoothed_label = discourtesy(v, 1.0, "acceleration", mask=mask, smooth=3)
    assert smoothed_label.item() == pytest.approx(discourtesy(expected, 1.0, "acceleration").item())
    with pytest.raises(ValueError, match="odd"):
        discourtesy(v, 0.1, "jerk", smooth=4)


def test_unknown_metric_and_mode():
    with pytest.raises(ValueError, match="unknown discourtesy metric"):
        discourtesy(V, 1.0, "politeness")
    with pytest.raises(ValueError, match="unknown discourtesy mode"):
        discourtesy(V, 1.0, "speed", mode="signed")
