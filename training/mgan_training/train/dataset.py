"""Training data: dataset specs (procedural, folders, Deschaintre, mixes) and the seeded batch stream."""

from __future__ import annotations

from pathlib import Path

from mgan_runtime.errors import DataError, MganError

from .. import data
from .distributed import DistInfo


def open_dataset(spec: str, resolution: int, seed: int = 0):
    """Open a dataset of :mod:`mgan_training.data` from its command-line spec.

    Args:
        spec: ``procedural``, a folder ``DIR`` (:class:`~mgan_training.data.MapFolderDataset`),
            ``deschaintre:DIR`` (5-tile PNGs) or ``mix:SPEC,SPEC,...`` of those (equal weights).
        resolution: training resolution R.
        seed: data seed (item ``i`` is a pure function of ``(seed, i)``).

    Returns:
        A dataset: ``dataset[i] -> float32 [9, R, R]``, ``dataset.resolution``.

    Raises:
        DataError: unknown spec, missing or empty folder, unreadable or mismatched materials.
    """
    spec = str(spec).strip()
    try:
        if not spec:
            raise DataError("dataset: empty spec")
        if spec.startswith("mix:"):
            parts = [p.strip() for p in spec[4:].split(",") if p.strip()]
            if not parts:
                raise DataError("dataset mix: expected mix:SPEC,SPEC (for example mix:procedural,DIR)")
            return data.MixedDataset([open_dataset(p, resolution, seed + 1 + i) for i, p in enumerate(parts)],
                                  seed=seed)
        if spec == "procedural":
            return data.ProceduralDataset(resolution, seed)
        if spec.startswith("deschaintre:"):
            return data.DeschaintreDataset(spec[len("deschaintre:"):], resolution, seed)
        if not Path(spec).is_dir():
            raise DataError(f"dataset {spec}: not 'procedural', 'deschaintre:DIR', 'mix:A,B' or an "
                            f"existing folder")
        return data.MapFolderDataset(spec, resolution, seed)
    except ValueError as e:  # bad resolution or weights
        raise DataError(f"dataset {spec}: {e}") from None


def dataset_name(spec: str) -> str:
    """Short name of a dataset spec for run folders: ``procedural``, ``DIRNAME``, ``mix-...``."""
    spec = str(spec).strip()
    if spec.startswith("mix:"):
        return "mix-" + "-".join(dataset_name(p) for p in spec[4:].split(",") if p.strip())
    if spec.startswith("deschaintre:"):
        return "deschaintre-" + (Path(spec[len("deschaintre:"):]).resolve().name or "data")
    if spec == "procedural":
        return spec
    name = Path(spec).resolve().name or "data"
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def batch_iterator(dataset, batch_total: int, info: DistInfo, start_step: int = 0, workers: int = 0,
                   pin_memory: bool = False):
    """Endless iterator over this rank's real batches ``[B, 9, R, R]`` from step ``start_step``.

    Batch ``k`` of rank ``r`` holds items ``(k · world + r) · B + b``
    (:class:`mgan_training.data.BatchDataset`), so the stream does not depend on the workers
    and a resumed run reads what the uninterrupted one would have.
    """
    if batch_total % info.world_size:
        raise MganError(f"batch {batch_total} is not divisible by the {info.world_size} processes")
    per_rank = batch_total // info.world_size
    chunk = 1 << 20
    k = int(start_step)
    while True:
        loader = data.make_loader(dataset, per_rank, rank=info.rank, world_size=info.world_size,
                               start_batch=k, num_batches=chunk, num_workers=workers,
                               pin_memory=pin_memory)
        yield from loader
        k += chunk
