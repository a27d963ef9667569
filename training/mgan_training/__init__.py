"""mgan_training: torch side of the toolkit (renderer twin, networks, training, fitting)."""

from ._version import __version__  # noqa: F401
from .checkpoint import load_generator  # noqa: F401

__all__ = ["load_generator"]
