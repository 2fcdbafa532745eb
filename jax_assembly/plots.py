"""Training-curve plots of ``metrics.jsonl`` logs (headless, like :mod:`jax_assembly.render`:
figures are drawn on a ``FigureCanvasAgg`` and ``pyplot`` is never imported)."""
from __future__ import annotations

import json
import math
import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["plot_training_curves"]

_TIME_LIKE = {"step", "steps", "epoch", "time", "timestamp", "elapsed", "wall", "walltime"}
_SCHEDULES = {"lr", "learning_rate"}  # train series that are exact, so not smoothed


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _read_metrics(path):
    records = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{lineno}: invalid JSON ({e.msg})") from None
            if not isinstance(rec, dict) or not _is_number(rec.get("step")):
                raise ValueError(f"{path}:{lineno}: expected a JSON object with a numeric 'step'")
            rec["split"] = str(rec.get("split", "train"))
            records.append(rec)
    if not records:
        raise ValueError(f"{path}: no metric records (empty file)")
    return records


def _ema(y, smoothing):
    """Bias-corrected exponential moving average of ``y_T``."""
    out, m = np.empty_like(y), 0.0
    for k, v in enumerate(y):
        m = smoothing * m + (1 - smoothing) * v
        out[k] = m / (1 - smoothing ** (k + 1))
    return out


def plot_training_curves(metrics_jsonl_path, out_png, keys=None, *, smoothing=0.6, dpi=100):
    """Plot the metrics of a ``metrics.jsonl`` log, one subplot per key.

    Each non-blank line is a JSON object with a numeric ``"step"``, an optional
    ``"split"`` (default ``"train"``) and numeric metrics. Series are grouped
    by split and sorted by step; non-finite values are dropped. The train
    series is drawn raw (faint) plus a bias-corrected EMA (learning-rate
    schedules ``lr``/``learning_rate`` unsmoothed); other splits (e.g.
    ``"val"``) as lines with markers. Keys containing ``"loss"`` whose values
    are all positive use a log y axis (and are smoothed in log space).

    Args:
      metrics_jsonl_path: path of the JSON-lines log.
      out_png: output PNG path.
      keys: metric keys to plot, in order; default: every numeric key in
        order of first appearance, except step/time-like ones (``step``,
        ``epoch``, ``time``, ``timestamp``, ``elapsed``, ``wall``, ... as a
        ``/``- or ``_``-separated word of the key).
      smoothing: EMA factor in ``[0, 1)`` for the train series (0: none).
      dpi: resolution in pixels per inch.

    Returns:
      ``out_png``.

    Raises:
      ValueError: naming the file, if it holds no records or a malformed line,
        if a requested key never occurs, or if there is no metric to plot.
    """
    if not 0.0 <= smoothing < 1.0:
        raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
    records = _read_metrics(metrics_jsonl_path)
    present = {}
    for rec in records:
        present.update((k, None) for k, v in rec.items() if _is_number(v))
    if keys is None:
        keys = [k for k in present
                if not _TIME_LIKE & set(k.lower().replace("/", "_").split("_"))]
    missing = [k for k in keys if k not in present]
    if missing:
        raise ValueError(f"{metrics_jsonl_path}: keys {missing} not found (numeric keys: {list(present)})")
    if not keys:
        raise ValueError(f"{metrics_jsonl_path}: no numeric metrics besides step/time")

    # colour C0 is always train, C1, C2, ... the other splits in sorted order
    splits = ["train"] + sorted({rec["split"] for rec in records} - {"train"})
    ncols = min(3, len(keys))
    nrows = math.ceil(len(keys) / ncols)
    fig = Figure(figsize=(4.0 * ncols, 3.0 * nrows), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[len(keys):]:
        ax.set_axis_off()
    for ax, key in zip(axes, keys):
        series = {}
        for split in splits:
            xy = np.array([(r["step"], r[key]) for r in records
                           if r["split"] == split and _is_number(r.get(key))], float)
            xy = xy.reshape(-1, 2)
            xy = xy[np.isfinite(xy).all(axis=1)]
            if len(xy):
                series[split] = xy[np.argsort(xy[:, 0], kind="stable")]
        log = ("loss" in key.lower() and bool(series)
               and all(bool(np.all(xy[:, 1] > 0)) for xy in series.values()))
        for c, split in enumerate(splits):
            if split not in series:
                continue
            x, y = series[split].T
            color = f"C{c}"
            if split != "train":
                ax.plot(x, y, color=color, marker="o", markersize=3, linewidth=1.2, label=split)
            elif key.lower().split("/")[-1] in _SCHEDULES:
                ax.plot(x, y, color=color, linewidth=1.5, label=split)
            else:
                ax.plot(x, y, color=color, alpha=0.25, linewidth=0.8)
                smooth = np.exp(_ema(np.log(y), smoothing)) if log else _ema(y, smoothing)
                ax.plot(x, smooth, color=color, linewidth=1.5, label=split)
        if log:
            ax.set_yscale("log")
        if not series:
            ax.text(0.5, 0.5, "no finite values", ha="center", va="center", transform=ax.transAxes)
        else:
            ax.legend(fontsize="small")
        ax.set_title(key)
        ax.set_xlabel("step")
        ax.grid(True, alpha=0.3)
    parent = os.path.dirname(os.fspath(out_png))
    if parent:
        os.makedirs(parent, exist_ok=True)
    fig.savefig(out_png, dpi=dpi, format="png")
    return out_png
