"""The digest of a generator's weights: ``model_sha256`` of bundles and latent files.

A latent (W+ and noise) only means something for the weights it was fitted with. Both the
exporter (which writes ``model_sha256`` into the bundle manifest) and the fitting code (which
writes it into latent.npz) call :func:`weights_digest` on the same G_ema state dict, so a
latent fitted from a checkpoint is accepted by the bundle exported from that checkpoint and
refused by any other.

The digest is SHA-256 over the tensors in sorted key order; for each tensor it hashes, each
field preceded by its byte length as an 8-byte little-endian integer: the key (UTF-8), the
dtype name, the shape (comma-separated decimal), and the raw little-endian bytes. Floating
tensors are hashed as float32 (``"float32"`` as dtype name), so the digest does not change
when a state dict is moved between devices or saved and loaded again; other dtypes keep
their own. Non-persistent buffers are not in a state dict and so not in the digest.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["weights_digest"]


def _as_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, without importing torch here
        value = value.detach().cpu()
        if value.is_floating_point():
            value = value.float()
        return value.numpy()
    return np.asarray(value)


def _field(h, data: bytes) -> None:
    h.update(struct.pack("<Q", len(data)))
    h.update(data)


def weights_digest(state_dict: Mapping[str, Any]) -> str:
    """SHA-256 hex digest of a generator state dict (the ``G_ema`` weights).

    Args:
        state_dict: ``{key: tensor}`` (torch tensors or numpy arrays), e.g.
            ``generator.state_dict()`` or ``checkpoint["G_ema"]``.

    Returns:
        64 lowercase hex characters.

    Raises:
        TypeError: a key that is not a str.
    """
    h = hashlib.sha256()
    for key in sorted(state_dict):
        if not isinstance(key, str):
            raise TypeError(f"state dict keys must be str, found {key!r}")
        arr = _as_numpy(state_dict[key])
        if np.issubdtype(arr.dtype, np.floating):
            arr = arr.astype("<f4", copy=False)
        else:
            arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
        _field(h, key.encode("utf-8"))
        _field(h, arr.dtype.name.encode("ascii"))
        _field(h, ",".join(str(int(s)) for s in arr.shape).encode("ascii"))
        _field(h, np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()
