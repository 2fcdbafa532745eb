"""Validation PA and GD of training runs against training wall-clock minutes (the sum of the
train records' ``time``, so evaluation time is not counted).

    python scripts/mating/plot_wallclock.py OUT.png NAME=runs/X/metrics.jsonl [NAME=...]
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def val_curve(path):
    minutes, points = 0.0, []
    for line in open(path):
        if not line.strip():
            continue
        r = json.loads(line)
        if r.get("split", "train") == "train":
            minutes += r["time"] / 60
        else:
            points.append((minutes, 100 * r["pa"], r["gd"], 100 * r.get("pa_anchored", float("nan"))))
    return points


def main(out, runs):
    fig, (ax_pa, ax_gd) = plt.subplots(1, 2, figsize=(9, 3.4))
    for i, spec in enumerate(runs):
        name, path = spec.split("=", 1)
        pts = val_curve(path)
        m = [p[0] for p in pts]
        colour = f"C{i % 10}"  # one colour per run, the same in both panels
        ax_pa.plot(m, [p[1] for p in pts], "o-", color=colour, label=f"{name} PA")
        ax_pa.plot(m, [p[3] for p in pts], "x--", color=colour, label=f"{name} PA (anchored)")
        ax_gd.plot(m, [p[2] for p in pts], "o-", color=colour, label=name)
    ax_gd.axhline(2.207, color="grey", lw=0.8, ls=":", label="random rotations")
    for ax, ylabel in ((ax_pa, "validation PA %"), (ax_gd, "validation GD rad")):
        ax.set_xlabel("training wall-clock minutes (2 cores)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(sys.argv[1], sys.argv[2:])
