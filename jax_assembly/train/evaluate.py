"""Evaluation over batches and the paper-style results table."""
from __future__ import annotations

import functools
import json
from collections import defaultdict
from typing import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from .._jit import jit
from ..batch import arrays as batch_arrays
from ..config import Config
from ..geometry import apply_pose
from ..metrics import METRIC_NAMES, object_metrics
from ..model import forward

__all__ = ["evaluate", "summarize", "format_table", "summary_json", "assembly_equivariance", "equivariance_errors",
           "sampling_stability", "align_resampled", "TABLE_COLUMNS"]

# (metric key, column title, scale)
TABLE_COLUMNS = (
    ("rmse_r", "RMSE(R) deg", 1.0),
    ("gd", "GD rad", 1.0),
    ("rmse_t", "RMSE(T) x1e-2", 100.0),
    ("pa", "PA %", 100.0),
    ("mae_r", "MAE(R) deg", 1.0),
    ("mae_t", "MAE(T) x1e-2", 100.0),
    ("cd", "CD x1e-3", 1000.0),
    ("pa_anchored", "PA* %", 100.0),
    ("gd_anchored", "GD* rad", 1.0),
    ("rmse_t_anchored", "RMSE(T)* x1e-2", 100.0),
)


@functools.partial(jit, static_argnames="config")
def _predict_and_score(params, batch, config):
    out = forward(params, batch["points"], batch["mask"], config.model)
    m = object_metrics(batch["points"], batch["mask"], out["rot"], out["trans"], batch["rot"], batch["trans"])
    return out["rot"], out["trans"], m


def evaluate(params, config: Config, batches: Iterable[dict], keep_predictions=False):
    """Run the model over ``batches`` (the loader's batch dicts).

    Returns ``{"metrics": {name: [num_objects] array}, "category": [...], "sample_id": [...],
    "num_parts": [...]}`` (plus ``"rot"``/``"trans"`` predictions if asked). Objects
    with no valid part (padding rows of a final partial batch) are dropped.
    """
    per = defaultdict(list)
    cats, ids, nparts, rots, transs = [], [], [], [], []
    for batch in batches:
        arrays = batch_arrays(batch, optional=False)
        R, t, m = _predict_and_score(params, arrays, config)
        keep = np.asarray(batch["mask"]).any(axis=1)
        for k in METRIC_NAMES:
            per[k].append(np.asarray(m[k])[keep])
        cats += [str(c) for c in np.asarray(batch["category"])[keep]]
        ids += [str(c) for c in np.asarray(batch["sample_id"])[keep]]
        nparts.append(np.asarray(batch["mask"]).sum(1)[keep])
        if keep_predictions:
            rots.append(np.asarray(R)[keep])
            transs.append(np.asarray(t)[keep])
    result = {
        "metrics": {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in per.items()},
        "category": cats,
        "sample_id": ids,
        "num_parts": np.concatenate(nparts) if nparts else np.zeros((0,), int),
    }
    if keep_predictions:
        result["rot"] = np.concatenate(rots)
        result["trans"] = np.concatenate(transs)
    return result


def _mean_row(metrics, idx=None):
    return {k: float(np.mean(v if idx is None else v[idx])) for k, v in metrics.items()}


def summarize(result) -> dict:
    """Means over objects: ``{"overall": {...}, "per_category": {cat: {...}}, "num_objects": {...}}``
    (raw metric units: radians, degrees, unit-box lengths, PA as a fraction)."""
    m, cats = result["metrics"], np.asarray(result["category"])
    if len(cats) == 0:
        raise ValueError("no objects were evaluated (empty split?)")
    out = {"overall": _mean_row(m), "per_category": {}, "num_objects": {"overall": int(len(cats))}}
    for c in sorted(set(cats.tolist())):
        idx = np.nonzero(cats == c)[0]
        out["per_category"][c] = _mean_row(m, idx)
        out["num_objects"][c] = int(len(idx))
    return out


def format_table(summary: dict, title: str = "") -> str:
    """The paper-style table (overall row, then one row per category)."""
    head = ["", "n"] + [c[1] for c in TABLE_COLUMNS]
    rows = [["overall", str(summary["num_objects"]["overall"])] + [f"{summary['overall'][k] * s:.2f}" for k, _, s in TABLE_COLUMNS]]
    for cat, vals in summary["per_category"].items():
        rows.append([cat, str(summary["num_objects"][cat])] + [f"{vals[k] * s:.2f}" for k, _, s in TABLE_COLUMNS])
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "| " + " | ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths))) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    lines = ([title] if title else []) + [fmt(head), sep] + [fmt(r) for r in rows]
    lines.append("PA: per-part chamfer < 0.01 between the input points posed with the predicted and the GT pose.")
    lines.append("*: anchored: the largest part moved to its GT pose (with the whole prediction), the others scored.")
    return "\n".join(lines)


def summary_json(summary: dict) -> str:
    """JSON with both raw values and the table's scaled columns."""
    scaled = lambda row: {title: row[k] * s for k, title, s in TABLE_COLUMNS}
    doc = dict(summary)
    doc["table"] = {"overall": scaled(summary["overall"]),
                    "per_category": {c: scaled(v) for c, v in summary["per_category"].items()}}
    return json.dumps(doc, indent=2, sort_keys=True)


@functools.partial(jit, static_argnames=("config",))
def equivariance_errors(params, batch, Q_Bx3x3, config):
    """Rotate part 0 of every object about its centroid by ``Q``; return the mean
    displacement of its assembled points (``[B]``) and the largest displacement of any
    other part's assembled points (``[B]``)."""
    pts, mask = batch["points"], batch["mask"]
    out = forward(params, pts, mask, config.model)
    c = jnp.mean(pts[:, 0], axis=1, keepdims=True)
    rotated = pts.at[:, 0].set(apply_pose(Q_Bx3x3, c[:, 0], pts[:, 0] - c))
    out_q = forward(params, rotated, mask, config.model)
    A = apply_pose(out["rot"], out["trans"], pts)
    A_q = apply_pose(out_q["rot"], out_q["trans"], rotated)
    d = jnp.linalg.norm(A_q - A, axis=-1)                                   # B x P x N
    own = jnp.mean(d[:, 0], axis=-1)
    others = jnp.max(jnp.where(mask[:, 1:, None], d[:, 1:], 0.0), axis=(1, 2))
    return own, others


_equivariance_errors = equivariance_errors  # the name it had before it was public


def assembly_equivariance(params, config: Config, batches: Iterable[dict], seed: int = 0) -> dict:
    """How far the assembly moves when one input part is rotated (Haar-random, per object).

    ``own``: mean displacement of the rotated part's assembled points (0 for an exactly
    equivariant model); ``others``: the largest displacement of any other part's points
    (0 for the paper's design, whatever the head). Units: the unit-box object scale.
    """
    from ..geometry import random_rotation

    own, others = [], []
    key = jax.random.PRNGKey(seed)
    for i, batch in enumerate(batches):
        arrays = batch_arrays(batch, optional=False)
        Q = random_rotation(jax.random.fold_in(key, i), (arrays["points"].shape[0],))
        o, x = equivariance_errors(params, arrays, Q, config)
        keep = np.asarray(batch["mask"]).any(axis=1)
        own.append(np.asarray(o)[keep])
        others.append(np.asarray(x)[keep])
    own, others = np.concatenate(own), np.concatenate(others)
    return {"own_mean": float(own.mean()), "own_median": float(np.median(own)), "own_max": float(own.max()),
            "others_max": float(others.max()), "num_objects": int(len(own))}


def align_resampled(a, b):
    """Batch ``b``'s points of every part of batch ``a``, posed like ``a``'s part: ``b`` is the
    same objects sampled again (other points, other input rotations, parts in any order).
    Parts are matched by their ground-truth centroids; each matched part's points are brought
    to the canonical orientation through ``b``'s ground truth and into ``a``'s input frame
    through ``a``'s (``x_b R_b^T R_a``). Padded slots keep ``a``'s points. Returns
    ``[B, P, N, 3]``."""
    a_mask, b_mask = np.asarray(a["mask"], bool), np.asarray(b["mask"], bool)
    d_BxPxQ = np.linalg.norm(np.asarray(a["trans"])[:, :, None] - np.asarray(b["trans"])[:, None], axis=-1)
    q_BxP = np.argmin(np.where(b_mask[:, None, :], d_BxPxQ, np.inf), axis=-1)
    take = lambda x: np.take_along_axis(np.asarray(x), q_BxP.reshape(q_BxP.shape + (1,) * (np.ndim(x) - 2)), axis=1)
    moved = np.einsum("bpnj,bpkj,bpkl->bpnl", take(b["points"]), take(b["rot"]), np.asarray(a["rot"]))
    return np.where(a_mask[:, :, None, None], moved, a["points"]).astype(np.asarray(a["points"]).dtype)


@functools.partial(jit, static_argnames=("config",))
def _predict_rot(params, points, mask, config):
    return forward(params, points, mask, config.model)["rot"]


def sampling_stability(params, config: Config, dataset_a, dataset_b, batch_size: int = 16) -> dict:
    """How much the predicted rotation of a part depends on which surface points were drawn.

    ``dataset_a`` and ``dataset_b`` are the same split opened with different seeds, so every
    part is sampled twice independently. Sample ``b``'s points of each part are brought into
    sample ``a``'s input frame of that part (through the ground truth), so both inputs show
    the same part in the same pose and differ only in the points. Returns the geodesic
    distance (radians) between the two predicted rotations: ``median``, ``mean``, ``p90``
    over parts, and ``per_part``. Parts are matched between the two samplings by their
    ground-truth centroids.
    """
    if len(dataset_a) != len(dataset_b):
        raise ValueError("sampling_stability needs the same split opened twice")
    from ..geometry import geodesic_distance

    out = []
    for start in range(0, len(dataset_a), batch_size):
        idx = list(range(start, min(start + batch_size, len(dataset_a))))
        a = dataset_a.batch(idx)
        pts_b = align_resampled(a, dataset_b.batch(idx))
        Ra = _predict_rot(params, jnp.asarray(a["points"]), jnp.asarray(a["mask"]), config)
        Rb = _predict_rot(params, jnp.asarray(pts_b), jnp.asarray(a["mask"]), config)
        gd = np.asarray(geodesic_distance(Ra, Rb))
        out.append(gd[np.asarray(a["mask"])])
    d = np.concatenate(out)
    return {"median": float(np.median(d)), "mean": float(d.mean()), "p90": float(np.quantile(d, 0.9)),
            "num_parts": int(d.size), "per_part": d.tolist()}
