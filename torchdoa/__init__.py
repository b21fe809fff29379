"""torchdoa: binaural direction of arrival for robot heads, as batched PyTorch ops.

The layers, lowest first: :mod:`torchdoa.functional` (pure tensor ops),
:mod:`torchdoa.selectors` and :mod:`torchdoa.weightings` (methods by name),
:mod:`torchdoa.io` (config, dataset, reports, plots), :mod:`torchdoa.core` (the frame
model, the offline pipeline, the streaming module), :mod:`torchdoa.tuning`,
:mod:`torchdoa.experiments` and :mod:`torchdoa.apps` (command line, live loop, ROS 2).
"""
from importlib.metadata import PackageNotFoundError, version

from . import functional
from .core.frame_model import FrameModel
from .core.pipeline import Evaluation, Pipeline, Track
from .core.streaming import StreamingDOA
from .functional.framing import FrameGeometry
from .io.columns import ROW_COLUMNS, TRACK_HEADER
from .io.config import Params, SearchSpace, load_params, save_params
from .io.dataset import Dataset, Labels, Recording, load_dataset, write_dataset
from .selectors import SELECTORS, Selector, get_selector, register_selector
from .weightings import WEIGHTINGS, Weighting, get_weighting, register_weighting

try:
    __version__ = version("torchdoa")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = [
    "__version__", "functional", "Params", "SearchSpace", "load_params", "save_params",
    "Pipeline", "Track", "Evaluation", "StreamingDOA", "FrameModel", "FrameGeometry",
    "Dataset", "Labels", "Recording", "load_dataset", "write_dataset",
    "SELECTORS", "Selector", "register_selector", "get_selector",
    "WEIGHTINGS", "Weighting", "register_weighting", "get_weighting",
    "ROW_COLUMNS", "TRACK_HEADER",
]
