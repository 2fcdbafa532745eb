#!/usr/bin/env python3
"""Markdown tables of the archived 250-step runs with the paper's architecture
(docs/results/archive/paper_250/), as in docs/research/paper-architecture-250-steps.md.

    python scripts/paper_architecture/make_tables.py --out docs/results/archive/paper_250/tables.md
    python scripts/paper_architecture/make_tables.py perf          # the Performance table from docs/results/bench/bench_paper.json

``--plots`` also redraws sample_efficiency.png and every run's ``*.curves.png`` in the data
folder; without it nothing but ``--out`` (or stdout) is written.
"""
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import RESULTS, train_record  # noqa: E402  (scripts/common.py)

from jax_assembly.train.evaluate import TABLE_COLUMNS  # noqa: E402

HERE = os.path.join(RESULTS, "archive", "paper_250")  # the data folder (--data)

MAIN = ["RMSE(R) deg", "GD rad", "RMSE(T) x1e-2", "PA %", "CD x1e-3"]


def load(name):
    path = os.path.join(HERE, f"{name}.json")
    return json.load(open(path)) if os.path.exists(path) else None


def evaluated_step(res):
    ckpt = res.get("meta", {}).get("checkpoint_dir", "")
    return os.path.basename(ckpt) if os.path.basename(ckpt).isdigit() else "?"


def table(rows, title):
    out = [f"**{title}**", "", "| method | steps trained | evaluated step | train wall min | " + " | ".join(MAIN) + " |",
           "|---" * (len(MAIN) + 4) + "|"]
    for label, name in rows:
        res = load(name)
        if res is None:
            continue
        steps, minutes = train_record(name.split(".")[0], HERE)
        t = res["table"]["overall"]
        out.append(f"| {label} | {steps} | {evaluated_step(res)} | {minutes:.0f} | "
                   + " | ".join(f"{t[c]:.2f}" for c in MAIN) + " |")
    return "\n".join(out) + "\n"


def per_category(name, title):
    res = load(name)
    if res is None:
        return ""
    out = [f"**{title}**", "", "| category | n | " + " | ".join(MAIN) + " |", "|---" * (len(MAIN) + 2) + "|"]
    for cat, row in res["table"]["per_category"].items():
        out.append(f"| {cat} | {res['num_objects'][cat]} | " + " | ".join(f"{row[c]:.2f}" for c in MAIN) + " |")
    return "\n".join(out) + "\n"


def equivariance(rows, title):
    out = [f"**{title}**", "", "| model | own part moves (mean) | (max) | other parts move (max) |", "|---|---|---|---|"]
    for label, name in rows:
        res = load(name)
        if res is None or "equivariance" not in res:
            continue
        e = res["equivariance"]
        out.append(f"| {label} | {e['own_mean']:.2e} | {e['own_max']:.2e} | {e['others_max']:.2e} |")
    return "\n".join(out) + "\n"


# the public PyTorch release on this machine kind: its own VN_DGCNN(512) + Ori_Regressor(512)
# modules, torch CPU with 2 threads, 512 points, k = 20, median of 3 steps (see docs/performance.md
# for how they were measured)
RELEASE = {"per_part_8": 0.50, "per_part_32": 0.81, "forward_32": 12.2}


def perf_table(path=os.path.join(RESULTS, "bench", "bench_paper.json")):
    if not os.path.exists(path):
        return ""
    b = json.load(open(path))
    t8, t2, a = b["train_8_parts"], b["train_2_parts"], b["assemble"]
    rows = [
        ("training step, " + t8["batch"], f"{t8['step_s'] * 1e3:.0f} ms = {t8['step_per_part_s'] * 1e3:.1f} ms / part",
         "<= 50 ms / part", f"{RELEASE['per_part_32'] / t8['step_per_part_s']:.1f}x the release at 32 parts (810 ms / part), "
         f"{RELEASE['per_part_8'] / t8['step_per_part_s']:.1f}x its best (500 ms / part at 8 parts)"),
        ("training step, " + t2["batch"], f"{t2['step_s'] * 1e3:.0f} ms = {t2['step_per_part_s'] * 1e3:.1f} ms / part",
         "<= 50 ms / part", f"{RELEASE['per_part_32'] / t2['step_per_part_s']:.1f}x the release at 32 parts"),
        ("forward (generator loss), " + t8["batch"], f"{t8['forward_s'] * 1e3:.0f} ms",
         "", f"{RELEASE['forward_32'] / t8['forward_s']:.1f}x the release's encoder + regressor forward (12.2 s, 32 parts)"),
        ("backward / forward", f"{t8['backward_over_forward']:.2f} (8 parts), {t2['backward_over_forward']:.2f} (2 parts)",
         "<= 3", ""),
        ("first-call compile, training step", f"{t8['compile_s']:.1f} s", "<= 60 s", ""),
        ("`ja.assemble`, one 8-part object", f"{a['assemble_latency_s'] * 1e3:.0f} ms (compile {a['assemble_compile_s']:.1f} s)",
         "<= 150 ms", ""),
        ("`ja.assemble` throughput, " + a["throughput_batch"], f"{a['throughput_objects_per_s']:.1f} objects / s", "", ""),
        ("data loading per batch (" + t8["batch"] + ")",
         f"{b['loading_s_per_batch'] * 1e3:.1f} ms ({100 * b['loading_fraction_of_step']:.1f} % of a step)", "", ""),
        ("peak RSS, training step " + b["peak_rss_gb"]["batch"], f"{b['peak_rss_gb']['train_step']:.2f} GB", "<= 4 GB", ""),
        ("achieved FLOP rate in the training step",
         f"{t8['step_gflops_per_s']:.1f} GFLOP/s ({100 * t8['fraction_of_matmul_peak']:.1f} % of a "
         f"{b['matmul_peak_gflops_per_s']:.0f} GFLOP/s matmul measured in the same run)", "", ""),
    ]
    out = ["| measurement | this machine | target | note |", "|---|---|---|---|"]
    out += [f"| {m} | {v} | {t} | {n} |" for m, v, t, n in rows]
    return "\n".join(out) + "\n"


# sample efficiency: runs trained on the first K training objects of the mating split (K = 224 is all)
SAMPLE_K = (28, 112, 224)


def sample_name(base, k):
    return base if k == SAMPLE_K[-1] else f"{base}_k{k}"


def sample_efficiency(title, plot=None):
    models = [("ours (MLP head)", "mating"), ("baseline (DGCNN)", "mating_baseline")]
    cols = ["PA %", "GD rad", "RMSE(T) x1e-2", "CD x1e-3"]
    out = [f"**{title}**", "", "| model | training objects | evaluated step | " + " | ".join(cols) + " |",
           "|---" * (len(cols) + 3) + "|"]
    series = {}
    for label, base in models:
        for k in SAMPLE_K:
            res = load(sample_name(base, k))
            if res is None:
                continue
            t = res["table"]["overall"]
            series.setdefault(label, []).append((k, t))
            out.append(f"| {label} | {k} | {evaluated_step(res)} | " + " | ".join(f"{t[c]:.2f}" for c in cols) + " |")
    if series and plot:
        from matplotlib.figure import Figure
        fig = Figure(figsize=(8, 3))
        for ax, col in zip(fig.subplots(1, 3), ["PA %", "GD rad", "CD x1e-3"]):
            for label, pts in series.items():
                ax.plot([k for k, _ in pts], [t[col] for _, t in pts], "o-", label=label)
            ax.set_xlabel("training objects")
            ax.set_title(col)
        fig.axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(plot, dpi=80)
    return "\n".join(out) + "\n"


def curves(names):
    from jax_assembly.plots import plot_training_curves
    for name in names:
        src = os.path.join(HERE, f"{name}.metrics.jsonl")
        if os.path.exists(src):
            plot_training_curves(src, os.path.join(HERE, f"{name}.curves.png"),
                                 keys=["loss", "loss/rot", "loss/trans", "pa", "gd", "rmse_t"])


def tables(plots=False):
    main_rows = lambda b: [("ours (paper: MLP rotation head)", b), ("non-equivariant baseline (DGCNN)", f"{b}_baseline")]
    parts = [
        table(main_rows("mating"), "Synthetic two-part mating (validation, full SO(3) input rotations)"),
        table(main_rows("fracture"), "Synthetic multi-part fracture, 2..8 pieces (validation, full SO(3))"),
        table([("ours", "mating"), ("w/o Corr", "mating_no_corr"), ("w/o TE", "mating_no_te"),
               ("w/o Adv", "mating_no_adv")], "Ablations, synthetic two-part mating (validation, full SO(3))"),
        table([("ours", "fracture"), ("w/o Corr", "fracture_no_corr"), ("w/o TE", "fracture_no_te"),
               ("w/o Adv", "fracture_no_adv")], "Ablations, synthetic multi-part fracture (validation, full SO(3))"),
        *(per_category(b, f"Per category, {b}, ours (MLP head)") for b in ("mating", "fracture")),
        table([("ours (VN head), tested under z rotations", "zrot_vnhead.z"),
               ("ours (VN head), tested under SO(3)", "zrot_vnhead"),
               ("baseline, tested under z rotations", "zrot_baseline.z"),
               ("baseline, tested under SO(3)", "zrot_baseline")],
              "Trained with rotations about z only (mating)"),
        equivariance([("ours, MLP head (paper), mating", "mating"), ("ours, MLP head (paper), fracture", "fracture"),
                      ("ours, VN head, mating (trained with z rotations)", "zrot_vnhead"),
                      ("baseline, mating (trained with z rotations)", "zrot_baseline")],
                     "Equivariance error of the trained models (displacement of assembled points, unit-size objects)"),
        sample_efficiency("Sample efficiency, mating: trained on the first K of the 224 training objects (all 8 cuts "
                          "of each)", plot=os.path.join(HERE, "sample_efficiency.png") if plots else None),
    ]
    if plots:
        curves([f[: -len(".metrics.jsonl")] for f in sorted(os.listdir(HERE)) if f.endswith(".metrics.jsonl")])
    return "\n".join(parts)


def main(argv=None):
    global HERE
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", nargs="?", default="tables", choices=("tables", "perf"))
    ap.add_argument("--data", default=HERE, help="folder of the runs' JSON and metrics.jsonl (default: %(default)s)")
    ap.add_argument("--bench", default=os.path.join(RESULTS, "bench", "bench_paper.json"), help="bench JSON for 'perf'")
    ap.add_argument("--out", help="write the Markdown here (default: stdout)")
    ap.add_argument("--plots", action="store_true", help="also redraw the PNGs in the data folder")
    args = ap.parse_args(argv)
    HERE = args.data
    text = perf_table(args.bench) if args.what == "perf" else tables(plots=args.plots)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
        print(f"wrote {args.out}")
    else:
        print(text)


if __name__ == "__main__":
    main()
