"""gdmvs: depth-range-free multi-view stereo (GD-PoseMVS) for PyTorch."""

from gdmvs._version import __version__

__all__ = ["__version__"]
