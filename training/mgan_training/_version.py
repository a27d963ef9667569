"""The version of mgan_training (one place; the package and the checkpoints it writes read it)."""

__version__ = "0.1.0"
