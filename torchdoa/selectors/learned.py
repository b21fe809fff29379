"""The learned frame selector: a small MLP on features the pipeline already computes.

It predicts whether a frame's DOA is good (a speech frame whose azimuth is close to
the truth) from the SRMR of the causal history window and its band shares, the
power onset, the frame power, the height and sharpness of the GCC-PHAT peak and the
frame size. Its probability is the frame's ratio, selected by ``low < p < high`` as
every other ratio is. Features and probability are pure functions over tensors; the
weights travel as a list of tensors so that the streaming module scripts them.
Training lives in :mod:`torchdoa.learn`.
"""
import copy
from pathlib import Path
from typing import List, Optional, Union

import torch
from torch import Tensor, nn

from ..functional.framing import FrameGeometry
from ..functional.itd import gcc_from_spectra
from ..functional.voice import frame_power, srmr_band_energies, srmr_spectral_kernels
from ..models.files import check_sample_rate, load_model_file, model_meta, save_model_file
from .base import Selector, onset_with_previous

RAW_FEATURES = ("log_srmr", "share_0", "share_1", "share_2", "share_3", "share_4", "share_5",
                "share_6", "share_7", "log_power", "phat_peak", "phat_sharpness", "frame_s")
FEATURES = RAW_FEATURES + ("log_onset",)
N_RAW = len(RAW_FEATURES)
DEFAULT_MODEL = Path(__file__).parents[1] / "models" / "selector.pt"


def raw_selector_features(spectra: Tensor, basis: Tensor, band_energies: Tensor,
                          power: Tensor, frame_s: float) -> Tensor:
    """The per-frame features that need only the frame itself (no previous frame).

    Args:
        spectra: ``(..., frames, 2, 2, bins)`` from :func:`torchdoa.itd.frame_spectra`.
        basis: ``(2, bins, 2K + 1)``.
        band_energies: ``(..., frames, 8)`` SRMR band energies of the history window.
        power: ``(..., frames)`` mean power of the frame's mono mix.
        frame_s: the frame length in seconds.

    Returns:
        ``(..., frames, 13)`` in the order of :data:`RAW_FEATURES`.
    """
    corr = gcc_from_spectra(spectra, basis, "phat")
    peak = corr.amax(-1)
    sharp = (peak - corr.mean(-1)) / (corr.std(-1) + 1e-6)
    e = band_energies.clamp(min=0.0)
    half = e.size(-1) // 2
    log_srmr = (torch.log(e[..., :half].sum(-1) + 1e-10)
                - torch.log(e[..., half:].sum(-1) + 1e-10))
    shares = torch.log(e / (e.sum(-1, keepdim=True) + 1e-10) + 1e-6)
    return torch.cat([log_srmr.unsqueeze(-1), shares, torch.log(power + 1e-10).unsqueeze(-1),
                      peak.unsqueeze(-1), sharp.unsqueeze(-1),
                      torch.full_like(peak, frame_s).unsqueeze(-1)], -1)


def selector_features(raw: Tensor, onset: Tensor) -> Tensor:
    """All features: ``(..., frames, 13)`` raw and ``(..., frames)`` onset ratio ->
    ``(..., frames, 14)`` (:data:`FEATURES`); the onset enters as a clamped log."""
    log_onset = torch.log(onset.clamp(1e-6, 1e6))
    return torch.cat([raw, log_onset.unsqueeze(-1)], -1)


def selector_probability(features: Tensor, weights: List[Tensor]) -> Tensor:
    """The MLP's probability that each frame's DOA is good, ``(..., F) -> (...)``.

    ``weights``: ``[mean, std, w_1, b_1, ..., w_n, b_n]`` (``w_i`` shaped
    ``(out, in)``), as :meth:`FrameSelector.weight_list` gives them.
    """
    x = (features - weights[0]) / weights[1]
    n_layers = (len(weights) - 2) // 2
    for i in range(n_layers):
        x = x @ weights[2 + 2 * i].t() + weights[3 + 2 * i]
        if i < n_layers - 1:
            x = torch.relu(x)
    return torch.sigmoid(x.squeeze(-1))


class FrameSelector(nn.Module):
    """The selector's weights: input standardisation and an MLP ``F -> h -> h -> 1``.
    ``sample_rate``: of the audio it was trained on (Hz; 0 unknown), which
    ``learned`` checks."""

    def __init__(self, n_features: int = len(FEATURES), hidden: int = 48, sample_rate: int = 0):
        super().__init__()
        self.sample_rate = int(sample_rate)
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("std", torch.ones(n_features))
        self.net = nn.Sequential(nn.Linear(n_features, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def weight_list(self) -> List[Tensor]:
        out = [self.mean, self.std]
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                out += [layer.weight, layer.bias]
        return out

    def forward(self, features: Tensor) -> Tensor:
        """``(..., F) -> (...)`` probability."""
        return torch.sigmoid(self.logits(features))

    def logits(self, features: Tensor) -> Tensor:
        return self.net((features - self.mean) / self.std).squeeze(-1)


def save_selector(selector: FrameSelector, path: Union[str, Path], meta: Optional[dict] = None
                  ) -> None:
    """A ``.pt`` state dict plus the architecture, the training audio's sample rate and
    ``meta`` (how it was trained)."""
    save_model_file(path, selector.state_dict(), FEATURES, selector.sample_rate, meta,
                    hidden=selector.net[0].out_features)


def load_selector(path: Union[str, Path, None] = None) -> FrameSelector:
    """A selector saved by :func:`save_selector`; the packaged one when ``path`` is empty."""
    data = load_model_file(Path(path) if path else DEFAULT_MODEL, "selector", FEATURES)
    sel = FrameSelector(len(FEATURES), int(data["hidden"]), int(data["sample_rate"]))
    sel.load_state_dict(data["state_dict"])
    sel.eval()
    return sel


def selector_meta(path: Union[str, Path, None] = None) -> dict:
    return model_meta(Path(path) if path else DEFAULT_MODEL)


class LearnedSelector(Selector):
    """``learned``: the MLP's probability that the frame's DOA is good (module docstring).

    Its row is the 13 raw features and the frame power (``S = 14``); the onset, which
    needs the previous frame's power, joins them in :meth:`ratio`. ``model``: a
    :class:`FrameSelector` (default: ``selector_model``'s file, or the packaged one).
    """

    name = "learned"
    needs_spectra = True
    needs_history = True
    needs_previous = True
    probability = True
    needs_model = True
    options = ("selector_model",)

    def __init__(self, geometry: FrameGeometry, selector_model: str = "",
                 model: Optional[FrameSelector] = None):
        super().__init__(geometry)
        self.n_raw = N_RAW
        # A frozen copy: the selector runs inference (train_selector fits a FrameSelector).
        model = copy.deepcopy(model) if model is not None else load_selector(selector_model)
        check_sample_rate("selector", model.sample_rate, geometry.sample_rate, "train-selector")
        self.model = model.requires_grad_(False)
        self.register_buffer("history_kernels", srmr_spectral_kernels(
            geometry.history_length, geometry.sample_rate, torch.float64), persistent=False)

    def width(self) -> int:
        return self.n_raw + 1

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        energies = srmr_band_energies(history, float(self.sample_rate),
                                      self.history_kernels.to(history.dtype))
        power = frame_power(frames)
        raw = raw_selector_features(spectra, basis, energies, power,
                                    self.frame_length / float(self.sample_rate))
        return torch.cat([raw, power.unsqueeze(-1)], -1)

    def ratio(self, scores: Tensor, previous: Tensor, has_previous: Tensor,
              starts: Tensor) -> Tensor:
        n = self.n_raw
        onset = onset_with_previous(scores[..., n], previous[..., n], has_previous)
        return self.model(selector_features(scores[..., :n], onset))
