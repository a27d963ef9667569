"""The version of mgan_export (one place; the package and the bundles it writes read it)."""

__version__ = "0.1.0"
