"""gdmvs: depth-range-free multi-view stereo (GD-PoseMVS) for PyTorch.

>>> import gdmvs
>>> res = gdmvs.estimate_depth(ref, srcs, K, poses)  # doctest: +SKIP
>>> res.depth, res.confidence  # doctest: +SKIP
"""

from gdmvs._version import __version__
from gdmvs.api import DepthPredictor, DepthResult, estimate_depth
from gdmvs.config import ModelConfig, StageConfig, preset
from gdmvs.errors import GdmvsError, InputError, InputTypeError, WeightsError
from gdmvs.model import GDPoseMVS
from gdmvs.patchmatch import PatchMatchConfig
from gdmvs.weights import load_model, save_model

__all__ = [
    "DepthPredictor",
    "DepthResult",
    "GDPoseMVS",
    "GdmvsError",
    "InputError",
    "InputTypeError",
    "ModelConfig",
    "PatchMatchConfig",
    "StageConfig",
    "WeightsError",
    "__version__",
    "estimate_depth",
    "load_model",
    "preset",
    "save_model",
]
