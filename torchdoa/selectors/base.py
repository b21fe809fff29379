"""What every frame selector is: an ``nn.Module`` with two pure steps.

1. :meth:`Selector.scores`: a row of ``S`` numbers per frame from that frame alone
   (its samples, the two channels' spectra, the mono history window ending with it),
   so any set of frames can be computed in any order, in blocks, on a lattice.
2. :meth:`Selector.ratio`: the ratio ``r`` of consecutive frames from their rows and
   the row of the frame before the first (``previous``), which is all the state a
   stream carries between chunks. ``low < r < high`` selects the frame.

A subclass declares what it needs (spectra, history window, previous frame, a model,
the whole stream) and which :class:`~torchdoa.io.config.Params` fields it takes as
constructor options; :func:`torchdoa.selectors.register_selector` makes it known by
name to the pipeline, the searches, ``compare`` and the streaming module.
"""
from typing import Tuple

import torch
from torch import Tensor, nn

from ..functional.framing import FrameGeometry
from ..functional.voice import onset_ratio


class Selector(nn.Module):
    """Base class of frame selectors (see the module docstring).

    Class attributes: ``name``; ``needs_spectra`` (the ``(..., frames, 2, 2, L + 1)``
    spectra of :func:`torchdoa.functional.itd.frame_spectra`); ``needs_history`` (the
    ``(..., frames, W)`` windows); ``needs_previous`` (its ratio depends on the
    previous frame's row); ``probability`` (its ratio is a probability, decided by
    ``p > 0.5``); ``stream_level`` (the ratio comes from the whole stream, not from
    rows: :meth:`offline_ratio` and :meth:`observe`); ``needs_model`` (its
    ``__init__`` takes a ``model``, e.g. one trained in memory); ``options`` (names of the
    ``Params`` fields passed to ``__init__`` as keywords); ``detects_speech`` (it holds a
    speech detector whose say on every frame, kept or not, :meth:`speech` and
    :meth:`offline_speech` give: the tracker holds a track through the frames it calls
    speech).
    """

    name: str = ""
    needs_spectra: bool = False
    needs_history: bool = False
    needs_previous: bool = False
    probability: bool = False
    stream_level: bool = False
    needs_model: bool = False
    detects_speech: bool = False
    options: Tuple[str, ...] = ()

    def __init__(self, geometry: FrameGeometry):
        super().__init__()
        self.sample_rate = int(geometry.sample_rate)
        self.frame_length = int(geometry.frame_length)
        self.hop = int(geometry.hop)
        self.history_length = int(geometry.history_length)

    def width(self) -> int:
        """``S``, the length of a frame's row."""
        return 1

    def scores(self, frames: Tensor, spectra: Tensor, basis: Tensor, history: Tensor) -> Tensor:
        """``(..., frames, 2, L) -> (..., frames, S)``; ``spectra``, ``history`` are empty
        tensors unless declared needed, ``basis`` is the GCC lag basis ``(2, L + 1, 2K + 1)``."""
        raise NotImplementedError

    def ratio(self, scores: Tensor, previous: Tensor, has_previous: Tensor,
              starts: Tensor) -> Tensor:
        """``(..., frames, S) -> (..., frames)`` ratios of consecutive frames.

        ``previous``: ``(..., S)`` row of the frame before the first, used where
        ``has_previous`` (a bool scalar) holds; ``starts``: ``(frames,)`` int64 first
        samples of the frames since the stream began.
        """
        return scores[..., 0]

    def reads_timing_confidence(self) -> bool:
        """Whether a column of its rows is the timing method's own peak confidence
        (``confidence_timing = "own"``), which the frame model fills in
        (:meth:`with_timing_confidence`) since the selector does not see that correlation."""
        return False

    def with_timing_confidence(self, scores: Tensor, confidence: Tensor) -> Tensor:
        """``(..., frames, S)`` rows with the timing's ``(..., frames)`` peak confidence
        put in the column that reads it (unchanged where none does)."""
        return scores

    def observe(self, chunk: Tensor) -> None:
        """A stream-level selector's update with each new ``(2, n)`` chunk."""

    def reset(self) -> None:
        """Forget the stream (a stream-level selector's state)."""

    def speech(self, starts: Tensor) -> Tensor:
        """In a stream, whether the selector's speech detector calls each frame that
        starts at ``starts`` ``(frames,)`` speech, read as its ratio is (after the chunk
        that completed the frames): ``(frames,)`` bool, all true without a detector."""
        return torch.ones(starts.shape, dtype=torch.bool)

    def offline_speech(self, audio: Tensor, hop: int, frames: int) -> Tensor:
        """:meth:`speech` of the ``frames`` frames, ``hop`` apart, of ``(2, time)``
        audio: ``(frames,)`` bool."""
        return torch.ones(frames, dtype=torch.bool)

    def offline_ratio(self, audio: Tensor, hop: int, rows: Tensor) -> Tensor:
        """A stream-level selector's ratio of every frame, ``hop`` apart, of
        ``(2, time)`` audio; ``rows`` ``(frames, S)`` are those frames' :meth:`scores`
        (a gate that combines a row selector with the stream reads them)."""
        raise NotImplementedError


def stream_start_ratio(selector: Selector, rows: Tensor, hop: int) -> Tensor:
    """``selector``'s ratio of ``(..., frames, S)`` rows of consecutive frames, ``hop``
    samples apart, that start a stream (no previous frame): ``(..., frames)``."""
    previous = rows.new_zeros(list(rows.shape[:-2]) + [rows.size(-1)])
    starts = torch.arange(rows.size(-2), dtype=torch.int64) * hop
    return selector.ratio(rows, previous, torch.tensor(False), starts)


def onset_with_previous(power: Tensor, previous: Tensor, has_previous: Tensor) -> Tensor:
    """Power onset of consecutive frames continuing from the frame before them.

    ``power``: ``(..., frames)``; ``previous``: ``(...)``. Without a previous frame
    (a stream's first frame) the first ratio is 1, as :func:`onset_ratio` gives.
    """
    ratio = onset_ratio(torch.cat([previous.unsqueeze(-1), power], -1))[..., 1:]
    first = torch.arange(power.size(-1), device=power.device) == 0
    return torch.where(first & ~has_previous, torch.ones_like(ratio), ratio)
