"""bin/bench --quick runs and writes valid JSON (no timing assertions)."""
import json
import math
import os
import re
import subprocess
import sys

import chex

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_bench_quick_writes_valid_json(tmp_path):
    out = tmp_path / "bench.json"
    res = subprocess.run([sys.executable, os.path.join(ROOT, "bin", "bench"), "--quick", "--reps", "2", "--out", str(out),
                          "--set", "model.fa_width=12"],
                         capture_output=True, text=True, timeout=900, cwd=str(tmp_path))
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.load(open(out))
    for section in ("train_8_parts", "train_2_parts"):
        for key in ("step_s", "step_per_part_s", "forward_s", "compile_s", "step_gflops_per_s"):
            assert math.isfinite(doc[section][key]) and doc[section][key] >= 0, (section, key)
        # a difference of two medians of 2 runs: on a loaded machine it can come out negative
        assert math.isfinite(doc[section]["backward_over_forward"]), section
    assert doc["assemble"]["assemble_latency_s"] > 0 and doc["loading_s_per_batch"] > 0
    assert doc["peak_rss_gb"]["train_step"] > 0 and doc["matmul_peak_gflops_per_s"] > 0
    assert doc["machine"]["backend"] == "cpu" and doc["config"]["quick"] is True and doc["config"]["encoder"] == "fa"
    assert "train step" in res.stdout and "GFLOP/s" in res.stdout
    # the derived figures are what they are defined as, from the measured ones
    for section in ("train_8_parts", "train_2_parts"):
        s = doc[section]
        B, P, N = (int(w) for w in re.fullmatch(r"(\d+) objects x (\d+) parts x (\d+) points", s["batch"]).groups())
        assert B > 0 and P > 0 and N > 0
        derived = {"step_per_part_s": s["step_s"] / (B * P), "step_per_object_s": s["step_s"] / B,
                   "backward_over_forward": (s["forward_backward_s"] - s["forward_s"]) / s["forward_s"],
                   "step_gflops_per_s": s["step_gflop"] / s["step_s"],
                   "fraction_of_matmul_peak": s["step_gflops_per_s"] / doc["matmul_peak_gflops_per_s"]}
        chex.assert_trees_all_close({k: s[k] for k in derived}, derived, rtol=1e-12, atol=0.0)
        assert s["step_gflop"] > 0  # XLA's count of the compiled step, not a timing
    chex.assert_trees_all_close(doc["loading_fraction_of_step"], doc["loading_s_per_batch"] / doc["train_8_parts"]["step_s"],
                                rtol=1e-12, atol=0.0)
    # --set changes what is measured, and the JSON says so
    assert doc["config"]["fa_width"] == 12 and doc["config"]["overrides"] == ["model.fa_width=12"]
    # the matching rows: the quick sizes, every figure finite, the growth exponent what it is
    # defined as, and the table (also alone, as --matching-only prints it) shows one row each
    m = doc["matching"]
    assert [r["pieces"] for r in m["rows"]] == [2, 3] and [r["pairs"] for r in m["rows"]] == [1, 3]
    for r in m["rows"]:
        for key in ("s_per_object", "pair_hypotheses_s", "global_solve_s", "compile_s", "gflop", "register_s",
                    "register_compile_s"):
            assert math.isfinite(r[key]) and r[key] > 0, key
        assert 1 <= r["placed"] <= r["pieces"] and 0 <= r["within_0.05"] <= r["pieces"]
        assert 0 <= r["touching_pairs"] <= r["pairs"]
    (a, b) = m["rows"]
    chex.assert_trees_all_close(m["growth_exponent"], math.log(b["s_per_object"] / a["s_per_object"]) / math.log(1.5),
                                rtol=1e-9, atol=0.0)
    from jax_assembly.bench import format_report
    alone = format_report({"machine": doc["machine"], "matching": m})
    assert "matching solve, 2 pieces" in res.stdout and "matching solve, 3 pieces" in alone
    assert "registration on contact points, 3 pieces" in alone
    assert "train step" not in alone and alone.count("\n") == 4


def test_bench_rejects_an_unknown_key():
    res = subprocess.run([sys.executable, os.path.join(ROOT, "bin", "bench"), "--quick", "--set", "model.no_such=1"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "unknown config key" in res.stderr


def test_cut_cloud_gives_voronoi_pieces_whose_walls_carry_matches():
    """cut_cloud's pieces: in the unit cube and disjoint (no point in two pieces), and their walls
    carry matches: the true matches (radius 0.04) join every piece to some other."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax_assembly import solve
    from jax_assembly.bench import cut_cloud
    pts = cut_cloud(4, 64, seed=3)
    assert pts.shape == (4, 64, 3) and np.all(np.abs(pts) <= 0.5)
    eye = jnp.broadcast_to(jnp.eye(3), (4, 3, 3))
    m = solve.true_matches(jnp.asarray(pts), jnp.ones(4, bool), eye, jnp.zeros((4, 3)))
    touching = np.asarray(jnp.sum(m.weight, -1)) > 0
    assert touching.any(1).all() and not np.diag(touching).any()
    # the pieces do not overlap: a point's nearest point of another piece is never at distance 0
    d = np.linalg.norm(pts[:, None, :, None] - pts[None, :, None], axis=-1)                   # i, j, n, m
    assert all(d[i, j].min() > 0 for i in range(4) for j in range(4) if i != j)


def test_a_measuring_subprocess_reports_its_own_peak_not_its_parents():
    """``own_peak_rss_kib`` in a child of a process holding 1 GB reports the child's memory (a
    bare interpreter: well under 200 MB); ``ru_maxrss`` there would report the parent's 1 GB."""
    import numpy as np
    held = np.ones(2 ** 27)  # 1 GiB, touched
    code = ("import importlib.util, sys; spec = importlib.util.spec_from_file_location('b', sys.argv[1]); "
            "b = importlib.util.module_from_spec(spec); spec.loader.exec_module(b); print(b.own_peak_rss_kib())")
    out = subprocess.run([sys.executable, "-c", code, os.path.join(ROOT, "jax_assembly", "bench.py")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    child_kib = int(out.stdout.strip().splitlines()[-1])
    assert 0 < child_kib < 200 * 1024, child_kib
    assert held.sum() == 2 ** 27
