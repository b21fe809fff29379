"""Timing methods (correlation weightings) by name: one file per method and a registry.

>>> sorted(WEIGHTINGS)  # doctest: +NORMALIZE_WHITESPACE
['agree_phat_learned_phat', 'agree_phat_whitened_gcc', 'cc', 'learned_phat',
 'learned_phat+integrated', 'noise_subtracted_phat', 'noise_subtracted_phat+integrated',
 'phat', 'phat+integrated', 'phat_beta', 'phat_or_learned_phat',
 'phat_or_snr_weighted_phat', 'phat_or_whitened_gcc', 'scot', 'snr_weighted_phat',
 'snr_weighted_phat+integrated', 'whitened_gcc', 'whitened_gcc+integrated', 'xcorr']

A new weighting is a :class:`Weighting` subclass and one :func:`register_weighting`
call; the pipeline, the searches and the streaming module then take it by name.
"""
from typing import Dict, Type

from .base import Weighting
from .cc import PlainGCC
from .integrated import integrated
from .learned_phat import LearnedPHAT
from .noise import NoiseAware
from .noise_subtracted_phat import NoiseSubtractedPHAT
from .phat import PHAT
from .phat_beta import PHATBeta
from .scot import SCOT
from .snr_weighted_phat import SNRWeightedPHAT
from .sure_phat import agree_phat, phat_or
from .whitened_gcc import WhitenedGCC
from .xcorr import CrossCorrelation

WEIGHTINGS: Dict[str, Type[Weighting]] = {}


def register_weighting(cls: Type[Weighting]) -> Type[Weighting]:
    """Make ``cls`` known by ``cls.name`` (usable as a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Weighting)) or not cls.name:
        raise ValueError(f"a weighting is a Weighting subclass with a name, got {cls!r}")
    WEIGHTINGS[cls.name] = cls
    return cls


def get_weighting(name: str) -> Type[Weighting]:
    """The registered weighting class called ``name`` (a clear error otherwise)."""
    try:
        return WEIGHTINGS[name]
    except KeyError:
        raise ValueError(f"unknown timing method '{name}': expected one of "
                         f"{', '.join(WEIGHTINGS)}") from None


for _cls in (CrossCorrelation, PlainGCC, PHAT, SCOT, PHATBeta, NoiseSubtractedPHAT,
             SNRWeightedPHAT, WhitenedGCC, LearnedPHAT, integrated(PHAT), integrated(WhitenedGCC),
             integrated(SNRWeightedPHAT), integrated(NoiseSubtractedPHAT),
             integrated(LearnedPHAT), phat_or(LearnedPHAT), phat_or(WhitenedGCC),
             phat_or(SNRWeightedPHAT), agree_phat(LearnedPHAT), agree_phat(WhitenedGCC)):
    register_weighting(_cls)

__all__ = ["Weighting", "NoiseAware", "WEIGHTINGS", "register_weighting", "get_weighting"]
