"""``learned_phat``: GCC-PHAT weighted per frequency band by a small network that reads
the frame's spectra and the causal noise estimate before it
(:mod:`torchdoa.functional.tf_weighting`).

The network is one MLP ``9 -> h -> h -> 1`` shared by every band (2 881 weights at
``h = 48``) on standardised :func:`~torchdoa.functional.tf_weighting.band_features`,
its sigmoid the band's weight. It works on ``B = 256`` bands whatever the frame size,
so one model serves every framing and costs the same per frame. The package ships one
trained on kemar-dev (``torchdoa/models/weighting.pt``); ``torchdoa train-weighting``
retrains it on a user's labelled recordings (:mod:`torchdoa.tuning.weighting_training`).
"""
import copy
from pathlib import Path
from typing import Optional, Union

import torch
from torch import Tensor, nn

from ..functional.framing import FrameGeometry
from ..functional.tf_weighting import (
    BANDS,
    FEATURES,
    band_features,
    band_index,
    band_inverse_snr,
    band_weighted_phat,
    floored_weights,
)
from ..models.files import check_sample_rate, load_model_file, model_meta, save_model_file
from .noise import NOISE_OPTIONS, NoiseAware

DEFAULT_MODEL = Path(__file__).parents[1] / "models" / "weighting.pt"
# A new network's last bias: sigmoid(4) = 0.98 in every band, PHAT up to a constant.
START_BIAS = 4.0


class BandWeightNet(nn.Module):
    """Input standardisation and an MLP ``F -> h -> h -> 1`` applied to every band:
    ``(..., B, F)`` features -> ``(..., B)`` weights in ``(0, 1)``. ``sample_rate``: of
    the audio it was trained on (Hz; 0 unknown), which ``learned_phat`` checks."""

    def __init__(self, n_features: int = len(FEATURES), hidden: int = 48, bands: int = BANDS,
                 sample_rate: int = 0):
        super().__init__()
        self.bands = int(bands)
        self.sample_rate = int(sample_rate)
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("std", torch.ones(n_features))
        self.net = nn.Sequential(nn.Linear(n_features, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def logits(self, features: Tensor) -> Tensor:
        return self.net((features - self.mean) / self.std).squeeze(-1)

    def forward(self, features: Tensor) -> Tensor:
        return torch.sigmoid(self.logits(features))


def save_weighting(net: BandWeightNet, path: Union[str, Path], meta: Optional[dict] = None) -> None:
    """A ``.pt`` state dict with the architecture, the training audio's sample rate and
    ``meta`` (how it was trained)."""
    save_model_file(path, net.state_dict(), FEATURES, net.sample_rate, meta,
                    hidden=net.net[0].out_features, bands=net.bands)


def load_weighting(path: Union[str, Path, None] = None) -> BandWeightNet:
    """A network saved by :func:`save_weighting`; the packaged one when ``path`` is empty."""
    data = load_model_file(Path(path) if path else DEFAULT_MODEL, "weighting", FEATURES)
    net = BandWeightNet(len(FEATURES), int(data["hidden"]), int(data["bands"]),
                        int(data["sample_rate"]))
    net.load_state_dict(data["state_dict"])
    return net.eval()


def weighting_meta(path: Union[str, Path, None] = None) -> dict:
    """What :func:`save_weighting` recorded of the training (the packaged model's by default)."""
    return model_meta(Path(path) if path else DEFAULT_MODEL)


class LearnedPHAT(NoiseAware):
    """``learned_phat`` (module docstring). ``model``: a :class:`BandWeightNet` (default:
    ``weighting_model``'s file, or the packaged one); ``band_floor``: every band's weight
    is ``band_floor + (1 - band_floor) w`` of the network's ``w`` (0: the network's, 1:
    plain PHAT), at inference only; ``band_floor_snr`` ``beta > 0`` scales each band's
    floor by ``max(1 - beta N / P, 0)`` against the noise estimate
    (:func:`~torchdoa.functional.tf_weighting.floored_weights`); the noise options are
    :class:`NoiseAware`'s, and should be the ones the model was trained with."""

    name = "learned_phat"
    needs_model = True
    options = NOISE_OPTIONS + ("weighting_model", "band_floor", "band_floor_snr")

    def __init__(self, geometry: FrameGeometry, weighting_model: str = "",
                 model: Optional[BandWeightNet] = None, band_floor: float = 0.0,
                 band_floor_snr: float = 0.0, **noise_options):
        super().__init__(geometry, **noise_options)
        if not 0.0 <= band_floor <= 1.0:
            raise ValueError(f"band_floor must be in [0, 1], got {band_floor!r}")
        if not band_floor_snr >= 0.0:
            raise ValueError(f"band_floor_snr must be >= 0, got {band_floor_snr!r}")
        self.band_floor = float(band_floor)
        self.band_floor_snr = float(band_floor_snr)
        # A frozen copy: the weighting runs inference (train_weighting fits the network).
        net = copy.deepcopy(model) if model is not None else load_weighting(weighting_model)
        check_sample_rate("weighting", net.sample_rate, geometry.sample_rate, "train-weighting")
        self.net = net.eval().requires_grad_(False)
        self.bands = int(net.bands)
        self.register_buffer("band_of_bin", band_index(self.bins, self.bands), persistent=False)

    def band_weights(self, spectra: Tensor, noise: Tensor) -> Tensor:
        """``(..., 2, 2, bins)`` spectra and ``(..., 4 bins)`` noise -> ``(..., B)``."""
        features = band_features(spectra, noise, self.band_of_bin, self.bands)
        w = self.net(features)
        # The network keeps a few bands and sends the rest near 0; a floor lets every band
        # speak a little, so a clear peak outside the network's bands still counts.
        return floored_weights(w, self.band_floor, band_inverse_snr(features), self.band_floor_snr)

    def weigh(self, spectra: Tensor, noise: Tensor, basis: Tensor) -> Tensor:
        return band_weighted_phat(spectra, self.band_weights(spectra, noise), self.band_of_bin,
                                  basis)
