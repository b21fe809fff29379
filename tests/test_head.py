import math

import numpy as np
import pytest
import torch

from torchdoa import head


def test_woodworth_round_trip():
    theta = torch.linspace(-math.pi / 2, math.pi / 2, 2001, dtype=torch.float64)
    for d in (0.15, 0.18, 0.255):
        back = head.woodworth_azimuth(head.woodworth_itd(theta, d), d)
        assert float((back - theta).abs().max()) < 1e-6


def test_woodworth_against_scipy_root():
    from scipy.optimize import brentq

    d, c = 0.18, 343.0
    for tau in np.linspace(-6e-4, 6e-4, 13):
        ref = brentq(lambda t, tau=tau: d / (2 * c) * (t + np.sin(t)) - tau, -math.pi / 2, math.pi / 2)
        got = float(head.woodworth_azimuth(torch.tensor(tau, dtype=torch.float64), d, c))
        assert got == pytest.approx(ref, abs=1e-10)


def test_clipping_and_sign():
    d = 0.18
    big = torch.tensor([1.0, -1.0], dtype=torch.float64)
    torch.testing.assert_close(head.woodworth_azimuth(big, d),
                               torch.tensor([math.pi / 2, -math.pi / 2], dtype=torch.float64))
    assert float(head.woodworth_azimuth(torch.tensor(1e-4), d)) > 0  # left first -> left
    torch.testing.assert_close(head.free_field_azimuth(big, d), head.woodworth_azimuth(big, d))


def test_free_field_inverse():
    theta = torch.linspace(-1.5, 1.5, 101, dtype=torch.float64)
    back = head.free_field_azimuth(head.free_field_itd(theta, 0.2), 0.2)
    assert float((back - theta).abs().max()) < 1e-12


def test_gradients_implicit_and_gradcheck():
    tau = torch.tensor([-3e-4, 1e-4, 4e-4], dtype=torch.float64, requires_grad=True)
    d = torch.tensor(0.18, dtype=torch.float64, requires_grad=True)
    theta = head.woodworth_azimuth(tau, d)
    theta.sum().backward()
    expected = 2 * 343.0 / 0.18 / (1 + torch.cos(theta.detach()))
    torch.testing.assert_close(tau.grad, expected)
    assert torch.autograd.gradcheck(lambda t, dd: head.woodworth_azimuth(t, dd),
                                    (tau.detach().requires_grad_(), d.detach().requires_grad_()))
    assert torch.autograd.gradcheck(lambda t: head.free_field_azimuth(t, 0.18),
                                    (tau.detach().requires_grad_(),))


def test_torchscript():
    s = torch.jit.script(head.woodworth_azimuth)
    tau = torch.linspace(-6e-4, 6e-4, 7)
    torch.testing.assert_close(s(tau, 0.18, 343.0), head.woodworth_azimuth(tau, 0.18))
    s = torch.jit.script(head.azimuth_from_itd)
    torch.testing.assert_close(s(tau, 0.18, 343.0, "free_field"),
                               head.free_field_azimuth(tau, 0.18))


def test_fit_ear_distance_with_outliers():
    rng = np.random.default_rng(0)
    theta = torch.from_numpy(rng.uniform(-1.3, 1.3, 400))
    tau = head.woodworth_itd(theta, 0.21) + torch.from_numpy(rng.normal(0, 1e-5, 400))
    bad = torch.from_numpy(rng.random(400) < 0.25)  # a quarter are reflections
    tau = torch.where(bad, torch.from_numpy(rng.uniform(-6e-4, 6e-4, 400)), tau)
    assert head.fit_ear_distance(tau, theta) == pytest.approx(0.21, rel=0.01)
