"""mgan_training: torch side of the toolkit (renderer twin, networks, training, fitting)."""

__version__ = "0.1.0"

from .checkpoint import load_generator  # noqa: E402,F401

__all__ = ["load_generator"]
