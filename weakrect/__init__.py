"""weakrect: weak rectification of handheld video for self-supervised depth training.

The Python API (``weakrect.api``), imported on first use so that ``import weakrect`` loads neither
torch nor h5py:

- ``rectify_pair(image0, image1, K, distortion=None, config=None)``: one pair through the pipeline's
  own stages (match, pose, filter, half-rotation warp, crop), a :class:`RectifiedPair`.
- ``estimate_relative_pose(points0, points1, K, ...)``: the pipeline's pose stage on your matches, a
  :class:`RelativePose`.
- ``open_dataset(path)``: a dataset written by ``weakrect preprocess``, pair by pair (no torch), a
  :class:`WeakrectDataset`.
- ``PairDataset(paths, size=None, augment=False)``: its pairs as a torch Dataset, with their K.
"""

from ._version import __version__

# The names weakrect.api provides (its own module imports only numpy), imported on first access.
from .api import __all__ as _API

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        from . import api

        value = getattr(api, name)
        globals()[name] = value  # later lookups skip __getattr__
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
