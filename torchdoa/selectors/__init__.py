"""Frame selectors by name: one file per method and a registry, as
pyroomacoustics keeps its ``doa.algorithms``.

>>> sorted(SELECTORS)[:3]
['confidence', 'learned', 'learned+confidence']

A new selector is a :class:`Selector` subclass and one :func:`register_selector`
call; the pipeline, the grid and TPE searches, ``compare`` and the streaming module
(TorchScript and ``torch.export``) then take it by name.
"""
from typing import Dict, Type

from .base import Selector, onset_with_previous
from .confidence import ConfidenceSelector
from .gated import confidence_gated, silero_gated
from .learned import LearnedSelector
from .power_onset import PowerOnset
from .power_onset_literal import LiteralPowerOnset
from .silero import SileroSelector
from .srmr import SRMR
from .srmr_causal import CausalSRMR

SELECTORS: Dict[str, Type[Selector]] = {}


def register_selector(cls: Type[Selector]) -> Type[Selector]:
    """Make ``cls`` known by ``cls.name`` (usable as a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Selector)) or not cls.name:
        raise ValueError(f"a selector is a Selector subclass with a name, got {cls!r}")
    SELECTORS[cls.name] = cls
    return cls


def get_selector(name: str) -> Type[Selector]:
    """The registered selector class called ``name`` (a clear error otherwise)."""
    try:
        return SELECTORS[name]
    except KeyError:
        raise ValueError(f"unknown frame selector '{name}': expected one of "
                         f"{', '.join(SELECTORS)}") from None


for _cls in (SRMR, PowerOnset, LiteralPowerOnset, CausalSRMR, LearnedSelector, SileroSelector,
             ConfidenceSelector, confidence_gated(SRMR), confidence_gated(LearnedSelector),
             silero_gated(SRMR), silero_gated(confidence_gated(SRMR))):
    register_selector(_cls)

__all__ = ["Selector", "SELECTORS", "register_selector", "get_selector", "onset_with_previous"]
