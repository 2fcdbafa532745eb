"""The batch contract between the data pipeline and the training / evaluation code.

A batch is a dict of arrays with a leading batch axis ``B`` and ``P = max_parts`` part slots::

    points        float32 [B, P, N, 3]   every real part centred and randomly rotated
                                          (padded slots all zeros)
    mask          bool    [B, P]         True for real parts
    rot           float32 [B, P, 3, 3]   ground truth: rot @ x + trans places a point x of
    trans         float32 [B, P, 3]      the part in the assembled object's frame
                                          (identity / zeros for padded slots)
    num_parts     int32   [B]
    category      str     [B]
    sample_id     str     [B]

:data:`BATCH_KEYS` are the arrays every step and metric reads; :data:`OPTIONAL_BATCH_KEYS`
are arrays a step reads when present (``azimuth_free`` ``bool [B]``: the object is a surface
of revolution, see :func:`jax_assembly.losses.best_azimuth`; ``pose_free`` ``bool [B]``: the
object's frame carries no orientation, so only its relative placement is supervised, see
:func:`jax_assembly.train.objective.generator_loss`). The string fields stay on the host.
"""
from __future__ import annotations

__all__ = ["BATCH_KEYS", "OPTIONAL_BATCH_KEYS", "arrays"]

BATCH_KEYS = ("points", "mask", "rot", "trans")
OPTIONAL_BATCH_KEYS = ("azimuth_free", "pose_free")


def arrays(batch, optional: bool = True) -> dict:
    """The device arrays of ``batch``: :data:`BATCH_KEYS` (``KeyError`` naming a missing one)
    and, with ``optional``, whichever :data:`OPTIONAL_BATCH_KEYS` it holds."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise KeyError(f"batch lacks {', '.join(missing)} (a batch holds {', '.join(BATCH_KEYS)}; "
                       f"see jax_assembly.batch)")
    keys = BATCH_KEYS + (tuple(k for k in OPTIONAL_BATCH_KEYS if k in batch) if optional else ())
    return {k: batch[k] for k in keys}
