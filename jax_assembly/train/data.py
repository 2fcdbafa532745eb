"""Glue between a :class:`~jax_assembly.config.DataConfig` and the data package:
locating (or generating) the benchmark, opening splits, and batch streams by step."""
from __future__ import annotations

import os
from typing import Callable, Iterable

import numpy as np

from ..config import DataConfig

__all__ = ["ensure_benchmark", "family_options", "open_split", "pose_free_categories", "DatasetBatchSource", "pad_batch", "eval_batches"]


def _split_file(dcfg: DataConfig, split: str) -> str:
    return os.path.join(dcfg.root, f"{dcfg.subset_name}.{split}.txt")


def ensure_benchmark(dcfg: DataConfig, log: Callable[[str], None] = print, progress: bool = True) -> str:
    """The dataset root. With ``dcfg.generate`` (synthetic tasks) the benchmark is
    generated there first, or completed if an earlier generation was interrupted;
    on a complete benchmark this only verifies it (about a second)."""
    from ..data import generate_benchmark

    root = os.path.abspath(dcfg.root)
    splits = ("train", "val", "test") if dcfg.test_fraction > 0 else ("train", "val")
    splits += ("heldout",) if dcfg.heldout_families else ()
    missing = [f"{dcfg.subset_name}.{s}.txt" for s in splits if not os.path.isfile(_split_file(dcfg, s))]
    done = not missing
    if not dcfg.generate:
        if not done and dcfg.layout in ("auto", "breaking_bad"):
            raise FileNotFoundError(
                f"no complete {dcfg.subset_name!r} benchmark under {root} (missing {', '.join(missing)}); "
                "generate it with bin/make-data or set data.generate=True")
        return root
    if dcfg.task not in ("mating", "fracture"):
        raise ValueError(f"data.generate=True needs data.task 'mating' or 'fracture', got {dcfg.task!r}")
    if not done:
        log(f"generating the synthetic {dcfg.task} benchmark ({dcfg.num_shapes} shapes x "
            f"{dcfg.cuts_per_shape} samples) in {root}")
    report = generate_benchmark(
        dcfg.task, root, num_shapes=dcfg.num_shapes, seed=dcfg.gen_seed, cuts_per_shape=dcfg.cuts_per_shape,
        min_parts=dcfg.min_parts, max_parts=dcfg.max_parts, val_fraction=dcfg.val_fraction,
        test_fraction=dcfg.test_fraction, categories=list(dcfg.categories) or None,
        subset=dcfg.subset_name, progress=progress and not done, **family_options(dcfg))
    if not done:
        log(str(report))
    return root


def family_options(dcfg: DataConfig) -> dict:
    """The shape-family arguments of :func:`~jax_assembly.data.generate_benchmark` set in ``dcfg``
    (none when it names no family and holds nothing out, so such a config generates what it did
    before the families existed)."""
    from ..data.families import parse_family_params

    out = {}
    if dcfg.families:
        out.update(families=tuple(dcfg.families), family_shapes=dcfg.family_shapes,
                   family_params=parse_family_params(dcfg.family_params))
    elif dcfg.family_params:
        raise ValueError("data.family_params is set but data.families names no family")
    if dcfg.heldout_families:
        out["heldout"] = tuple(dcfg.heldout_families)
    return out


def open_split(dcfg: DataConfig, split: str, *, seed: int = 0, rotation: str | None = None, limit: int = 0):
    """An :class:`~jax_assembly.data.AssemblyDataset` for ``split`` of the configured data."""
    from ..data import open_dataset

    return open_dataset(
        dcfg.root, subset=dcfg.subset_name, split=split, layout=dcfg.layout,
        num_points=dcfg.num_points, min_parts=dcfg.min_parts, max_parts=dcfg.max_parts,
        rotation=rotation or dcfg.rotation, seed=seed, limit=limit or None, whole_object=dcfg.whole_object)


def pose_free_categories(categories) -> tuple[str, ...]:
    """The names among ``categories`` whose shapes have no canonical pose (rule "none")."""
    from ..data.families import FAMILY_POSE_RULES

    return tuple(c for c in categories if FAMILY_POSE_RULES.get(c) == "none")


class DatasetBatchSource:
    """Training batches by global step: step ``s`` is batch ``s % n`` of epoch ``s // n``
    (``n`` full batches per epoch), each a pure function of ``(seed, epoch, index)``.

    With ``azimuth_free`` category names, every batch also carries ``azimuth_free`` (bool
    ``[B]``): the objects whose pose losses ignore a rotation of the whole object about z
    (``loss.azimuth_free``, see :func:`jax_assembly.losses.best_azimuth`). With ``pose_free``
    category names (by default those of ``dataset`` whose canonical pose is "none": the shape
    families, :data:`jax_assembly.data.families.FAMILY_POSE_RULES`), every batch carries
    ``pose_free`` (bool ``[B]``): the objects whose frame is a random rotation, scored on their
    parts' relative placement (see :func:`jax_assembly.train.objective.generator_loss`)."""

    def __init__(self, dataset, batch_size: int, prefetch: int = 2, azimuth_free=(), pose_free=None):
        if len(dataset) < batch_size:
            raise ValueError(f"{dataset.name}: {len(dataset)} samples, fewer than batch_size={batch_size}")
        self.dataset, self.batch_size, self.prefetch = dataset, batch_size, prefetch
        self.steps_per_epoch = len(dataset) // batch_size
        self.azimuth_free = tuple(azimuth_free)
        self.pose_free = tuple(pose_free_categories(dataset.categories) if pose_free is None else pose_free)

    def iterate(self, start_step: int):
        epoch, first = divmod(start_step, self.steps_per_epoch)
        while True:
            for batch in self.dataset.batches(self.batch_size, epoch, drop_last=True, start=first,
                                              prefetch=self.prefetch):
                if self.azimuth_free:
                    batch["azimuth_free"] = np.isin(batch["category"], self.azimuth_free)
                if self.pose_free:
                    batch["pose_free"] = np.isin(batch["category"], self.pose_free)
                yield batch
            epoch, first = epoch + 1, 0


def pad_batch(batch: dict, size: int) -> dict:
    """Pad a final partial batch to ``size`` objects with empty (all-masked) rows, so the
    jitted evaluation keeps one shape; :func:`~jax_assembly.train.evaluate` drops them."""
    b = len(batch["mask"])
    if b == size:
        return batch
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        fill = np.zeros((size - b,) + v.shape[1:], v.dtype)
        if k == "rot":
            fill[...] = np.eye(3, dtype=v.dtype)
        out[k] = np.concatenate([v, fill])
    return out


def eval_batches(dataset, batch_size: int, limit: int = 0, epochs: int = 1) -> Callable[[], Iterable[dict]]:
    """A callable giving the (fixed: epochs ``0..epochs-1``, unshuffled) evaluation batches,
    padded to ``batch_size``; ``limit`` > 0 evaluates only the first ``limit`` objects.
    ``epochs > 1`` evaluates every object that many times, each with other points and
    rotations (useful on a split of a few objects)."""
    def gen():
        for epoch in range(epochs):
            seen = 0
            for batch in dataset.batches(batch_size, epoch, shuffle=False, prefetch=2):
                if limit and seen >= limit:
                    break
                seen += len(batch["mask"])
                yield pad_batch(batch, batch_size)
    return gen
