"""The learnable phat_beta weighting against numpy."""
import numpy as np
import pytest
import torch

from torchdoa.config import Params
from torchdoa.itd import gcc

FS = 16000


def test_phat_beta_against_numpy():
    rng = np.random.default_rng(1)
    frames = rng.standard_normal((3, 2, 400))
    beta = np.array([1.0, 0.3, 0.0, 0.7])
    got = gcc(torch.from_numpy(frames), 10, "phat_beta", beta=torch.from_numpy(beta)).numpy()
    n = 800
    X = np.fft.rfft(frames[:, 0], n)
    Y = np.fft.rfft(frames[:, 1], n)
    G = X * np.conj(Y)
    bins = G.shape[-1]
    b = beta[(np.arange(bins) * len(beta)) // bins]
    corr = np.fft.irfft(G / (np.abs(G) + 1e-12) ** b, n)
    # lag j: c[j] = sum_n left[n] right[n + j] = irfft(G)[-j mod n]
    ref = np.stack([corr[:, (-j) % n] for j in range(-10, 11)], -1)
    np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-9)
    t = torch.from_numpy(frames)
    torch.testing.assert_close(gcc(t, 10, "phat_beta", beta=torch.ones(4, dtype=torch.float64)),
                               gcc(t, 10, "phat"))
    torch.testing.assert_close(gcc(t, 10, "phat_beta", beta=torch.zeros(4, dtype=torch.float64)),
                               gcc(t, 10, "cc"))


def test_phat_beta_needs_its_exponents():
    with pytest.raises(ValueError, match="phat_beta"):
        Params(timing="phat_beta")
