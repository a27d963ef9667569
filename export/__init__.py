"""mgan_export: ONNX export of MaterialGAN generators into a model bundle."""

__version__ = "0.1.0"
