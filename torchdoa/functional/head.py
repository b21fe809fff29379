"""Head models: ITD <-> azimuth, and the ear distance calibrated from labels.

Azimuth in radians, positive to the left (REP 103: x forward, y left).
Woodworth-Schlosberg (Eq. 8): ``tau = D / (2c) (theta + sin theta)``;
free field (Eq. 7): ``D sin theta = c tau``.
"""


from typing import Union

import torch
from torch import Tensor

MODELS = ("woodworth", "free_field")


def _like(value: Union[float, Tensor], ref: Tensor) -> Tensor:
    if isinstance(value, Tensor):
        return value.to(ref.dtype)
    return torch.full((), value, dtype=ref.dtype, device=ref.device)


def woodworth_itd(azimuth: Tensor, ear_distance: Union[float, Tensor],
                  c: float = 343.0) -> Tensor:
    """ITD in seconds of a source at ``azimuth`` rad (Eq. 8). ``(...) -> (...)``."""
    d = _like(ear_distance, azimuth)
    return d / (2.0 * c) * (azimuth + torch.sin(azimuth))


def woodworth_azimuth(itd: Tensor, ear_distance: Union[float, Tensor],
                      c: float = 343.0) -> Tensor:
    """Azimuth in rad in ``[-pi/2, pi/2]`` whose Woodworth ITD is ``itd`` (clipped to
    ``+-tau_max``).

    ``theta + sin theta = 2 c tau / D`` is solved by Newton's method from
    ``theta = u / 2``; on ``[-pi/2, pi/2]`` the function is monotone with slope in
    ``[1, 2]`` and concave on each side, so the iteration converges monotonically
    (8 steps reach float64 precision). The last step is taken with gradients so the
    derivative is the implicit one, ``1 / (1 + cos theta)``, in ``itd`` and ``D``.

    Args:
        itd: ``(...)`` seconds.

    Returns:
        ``(...)`` radians. Autograd and TorchScript.
    """
    d = _like(ear_distance, itd)
    half_pi = 1.5707963267948966
    bound = half_pi + 1.0
    u = (2.0 * c * itd / d).clamp(-bound, bound)
    u0 = u.detach()
    theta = 0.5 * u0
    for _ in range(8):
        theta = theta - (theta + torch.sin(theta) - u0) / (1.0 + torch.cos(theta))
    theta = theta.clamp(-half_pi, half_pi)
    theta = theta - (theta + torch.sin(theta) - u) / (1.0 + torch.cos(theta))
    return theta.clamp(-half_pi, half_pi)


def free_field_itd(azimuth: Tensor, ear_distance: Union[float, Tensor],
                   c: float = 343.0) -> Tensor:
    """ITD in seconds of the free-field model (Eq. 7), ``D sin(theta) / c``."""
    d = _like(ear_distance, azimuth)
    return d * torch.sin(azimuth) / c


def free_field_azimuth(itd: Tensor, ear_distance: Union[float, Tensor],
                       c: float = 343.0) -> Tensor:
    """Azimuth in rad of the free-field model, ``asin(clip(c tau / D, -1, 1))``."""
    d = _like(ear_distance, itd)
    return torch.asin((c * itd / d).clamp(-1.0, 1.0))


def azimuth_from_itd(itd: Tensor, ear_distance: Union[float, Tensor], c: float = 343.0,
                     model: str = "woodworth") -> Tensor:
    """Azimuth in rad by ``woodworth`` (default) or ``free_field``. ``(...) -> (...)``."""
    if model == "woodworth":
        return woodworth_azimuth(itd, ear_distance, c)
    if model == "free_field":
        return free_field_azimuth(itd, ear_distance, c)
    raise ValueError(f"unknown head model '{model}': expected woodworth or free_field")


def itd_from_azimuth(azimuth: Tensor, ear_distance: Union[float, Tensor], c: float = 343.0,
                     model: str = "woodworth") -> Tensor:
    """ITD in seconds by ``woodworth`` (default) or ``free_field``. ``(...) -> (...)``."""
    if model == "woodworth":
        return woodworth_itd(azimuth, ear_distance, c)
    if model == "free_field":
        return free_field_itd(azimuth, ear_distance, c)
    raise ValueError(f"unknown head model '{model}': expected woodworth or free_field")


def fit_ear_distance(itd: Tensor, azimuth: Tensor, c: float = 343.0,
                     model: str = "woodworth", iterations: int = 30) -> float:
    """Robust least-squares ear distance ``D`` for measured ITDs at known azimuths.

    Both head models are linear in ``D`` (``tau = D g(theta)``), so the fit is a
    regression through the origin. Reverberant frames give gross outliers, hence a
    Tukey biweight M-estimate (IRLS, scale from the median absolute deviation)
    started from the median of ``tau / g`` over off-centre frames.

    Args:
        itd: ``(n,)`` seconds. azimuth: ``(n,)`` rad.

    Returns:
        ``D`` in metres.
    """
    tau = itd.to(torch.float64).flatten()
    g = itd_from_azimuth(azimuth.to(torch.float64).flatten(), 1.0, c, model)
    off = g.abs() > 0.25 * g.abs().max().clamp(min=1e-30)
    if int(off.sum()) < 3:
        raise ValueError("need at least 3 frames away from straight ahead to fit the ear distance")
    d = float((tau[off] / g[off]).median())
    for _ in range(iterations):
        res = tau - d * g
        scale = 1.4826 * float((res - res.median()).abs().median())
        if scale <= 0:
            break
        u = res / (4.685 * scale)
        w = torch.where(u.abs() < 1, (1 - u.square()).square(), torch.zeros_like(u))
        d_new = float((w * g * tau).sum() / (w * g * g).sum().clamp(min=1e-300))
        if abs(d_new - d) < 1e-9 * abs(d):
            d = d_new
            break
        d = d_new
    return d
