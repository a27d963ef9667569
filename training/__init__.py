"""mgan_training: torch side of the toolkit (renderer twin, networks, training, fitting)."""

__version__ = "0.1.0"
