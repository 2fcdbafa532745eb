"""Markdown table of the probe candidates (docs/results/probe/probe300/*.json, written by
scripts/probe/probe_queue.sh, or docs/results/probe/translation/*.json, written by
scripts/probe/probe_translation.sh): fresh-sample GD, PA, RMSE(T) and the stability figure.

    python scripts/probe/probe_table.py [docs/results/probe/probe300 | docs/results/probe/translation]
"""
import json
import sys
from pathlib import Path

ORDER = ["recipe", "vn_gram_schmidt", "vn_svd", "vn_svd_attention_pool", "vn_svd_covariance", "vn_svd_cross",
         "vn_svd_eps0", "vn_svd_k32", "recipe_k32", "recipe_n512_small", "recipe_point10", "recipe_const_lr",
         "n512_base", "n512_canon", "n512_canon_sg", "n512_headnorm_none", "n512_nocorr", "n512_nocorr_tdist",
         "n512_resid_tdist", "n512_nocorr_tdist_1000"]


def main(folder="docs/results/probe/probe300"):
    files = {p.stem: p for p in Path(folder).glob("*.json")}
    names = [n for n in ORDER if n in files] + sorted(set(files) - set(ORDER))
    print("| run | GD rad | RMSE(R) deg | PA % | RMSE(T) x1e-2 | stability rad (median) |")
    print("|---|---|---|---|---|---|")
    for n in names:
        r = json.loads(files[n].read_text())
        o, s = r["overall"], r.get("stability", {})
        print(f"| `{n}` | {o['gd']:.2f} | {o['rmse_r']:.1f} | {100 * o['pa']:.1f} | {100 * o['rmse_t']:.2f} | "
              f"{s.get('median', float('nan')):.2f} |")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(*sys.argv[1:])
