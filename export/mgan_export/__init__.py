"""mgan_export: ONNX export of MaterialGAN generators into a model bundle."""

from ._version import __version__

__all__ = ["__version__", "export_bundle", "ExportOptions"]


def __getattr__(name):
    if name in ("export_bundle", "ExportOptions"):
        # lazy: `import mgan_export` (and `mgan-export --help`) stays light; torch comes on use
        from . import onnx_export
        return getattr(onnx_export, name)
    raise AttributeError(f"module 'mgan_export' has no attribute {name!r}")
