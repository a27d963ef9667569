"""mgan_runtime: the torch-free side of the MaterialGAN toolkit.

Shared contracts (maps, capture folders, latents, model bundles), the numpy GGX flash
renderer, and the ``mgan-render`` / ``mgan-capture`` commands. This package must never import
torch; ``tests/test_packaging.py`` enforces it.
"""

__version__ = "0.1.0"
