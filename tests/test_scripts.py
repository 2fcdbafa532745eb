"""The study scripts under ``scripts/<study>/`` are code: each answers ``--help`` (which runs its
imports), the table and plot scripts run on the committed results, every shell script parses,
and none reaches into a private name of the package.

All Python scripts run in one child process (one jax import for all of them, and no script's
settings leak into the test process); the whole file takes a few seconds.
"""
import ast
import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
PY_SCRIPTS = sorted(str(p.relative_to(SCRIPTS)) for p in SCRIPTS.glob("*/*.py"))   # study/name.py
SH_SCRIPTS = sorted(str(p.relative_to(SCRIPTS)) for p in SCRIPTS.glob("*/*.sh"))
HELPERS = sorted(p.name for p in SCRIPTS.glob("*.py"))                              # what the studies share

# name, script, arguments ({tmp} is a scratch folder): tiny real inputs, the committed results
RUNS = [
    ("make_tables", "paper_architecture/make_tables.py", ["--out", "{tmp}/tables.md"]),
    ("make_tables_perf", "paper_architecture/make_tables.py", ["perf", "--out", "{tmp}/perf.md"]),
    ("probe_table", "probe/probe_table.py", ["docs/results/probe/probe300"]),
    ("probe_table_translation", "probe/probe_table.py", ["docs/results/probe/translation"]),
    ("probe14_table", "mating/probe14_table.py", []),
    ("together_table", "together/together_table.py", []),
    ("recipe_table", "ablations/recipe_table.py", []),
    ("plot_wallclock", "mating/plot_wallclock.py",
     ["{tmp}/curves.png", "shipped=docs/results/shipped/mating/mating_24k.metrics.jsonl"]),
    ("release_probe_plot", "release/probe.py", ["--plot", "docs/results/release/probe_release.json",
                                                "docs/results/release/probe_paper_bn.json",
                                                "docs/results/release/probe_release_120.json", "--png", "{tmp}/probe.png"]),
    ("neighbor_max_ab", "performance/neighbor_max_ab.py", ["--points", "16", "--k", "4", "--channels", "4",
                                                           "--batch", "2", "--reps", "1"]),
]

DRIVER = r"""
import contextlib, io, json, os, runpy, sys, traceback
import jax  # first, so that no script's environment settings change the others' jax
scripts, jobs = sys.argv[1], json.loads(sys.argv[2])
sys.path.insert(0, scripts)
results = {}
for name, script, args in jobs:
    out = io.StringIO()
    sys.argv = [os.path.join(scripts, script), *args]
    code = 0
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(sys.argv[0], run_name="__main__")
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except Exception:
        code, out = 1, io.StringIO(out.getvalue() + traceback.format_exc())
    results[name] = {"code": code, "stdout": out.getvalue()}
print("RESULTS" + json.dumps(results))
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scripts")
    jobs = [(f"help:{s}", s, ["--help"]) for s in PY_SCRIPTS]
    jobs += [(n, s, [a.format(tmp=tmp) for a in args]) for n, s, args in RUNS]
    env = dict(os.environ, MPLBACKEND="Agg", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(SCRIPTS), json.dumps(jobs)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert "RESULTS" in proc.stdout, proc.stderr[-3000:]
    return json.loads(proc.stdout.split("RESULTS", 1)[1]), tmp


def test_the_scripts_folder_is_what_is_listed():
    """One folder a study, each listed in scripts/README.md; only the shared helpers at the top."""
    assert len(PY_SCRIPTS) >= 19 and len(SH_SCRIPTS) >= 6
    assert HELPERS == ["common.py"] and not list(SCRIPTS.glob("*.sh"))
    assert not list((ROOT / "docs" / "results").rglob("*.py")), "scripts belong in scripts/"
    index = (SCRIPTS / "README.md").read_text()
    for folder in sorted({p.split("/")[0] for p in PY_SCRIPTS + SH_SCRIPTS}):
        assert f"`{folder}/`" in index, f"scripts/README.md does not list {folder}/"


@pytest.mark.parametrize("script", PY_SCRIPTS)
def test_help(runs, script):
    r = runs[0][f"help:{script}"]
    assert r["code"] == 0, r["stdout"][-2000:]
    assert "python scripts/" in r["stdout"] or "usage:" in r["stdout"], r["stdout"][:500]


@pytest.mark.parametrize("script", SH_SCRIPTS)
def test_shell_scripts_parse(script):
    proc = subprocess.run(["bash", "-n", str(SCRIPTS / script)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("script", PY_SCRIPTS + HELPERS)
def test_only_the_public_api(script):
    """No ``jax_assembly._module`` and no ``_name`` imported from the package."""
    tree = ast.parse((SCRIPTS / script).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jax_assembly"):
            assert not any(part.startswith("_") for part in node.module.split(".")), node.module
            assert not any(a.name.startswith("_") for a in node.names), [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("jax_assembly"):
                    assert not any(part.startswith("_") for part in a.name.split(".")), a.name


def test_make_tables_reproduces_its_committed_file(runs):
    results, tmp = runs
    assert results["make_tables"]["code"] == 0, results["make_tables"]["stdout"][-2000:]
    committed = ROOT / "docs" / "results" / "archive" / "paper_250" / "tables.md"
    assert (tmp / "tables.md").read_text() == committed.read_text()
    assert results["make_tables_perf"]["code"] == 0, results["make_tables_perf"]["stdout"][-2000:]
    assert "| training step" in (tmp / "perf.md").read_text()


@pytest.mark.parametrize("name, rows", [("probe_table", 15), ("probe_table_translation", 8), ("probe14_table", 11),
                                        ("recipe_table", 11)])
def test_tables_from_the_committed_results(runs, name, rows):
    r = runs[0][name]
    assert r["code"] == 0, r["stdout"][-2000:]
    lines = [line for line in r["stdout"].splitlines() if line.startswith("| ") and not line.startswith("|---")]
    assert len(lines) == rows + 1  # the header and one row per run


def test_together_table_has_both_probes(runs):
    r = runs[0]["together_table"]
    assert r["code"] == 0, r["stdout"][-2000:]
    assert "**probe14" in r["stdout"] and "**fracture probe" in r["stdout"]
    recipe_rows = [line for line in r["stdout"].splitlines() if line.startswith("| the recipe")]
    assert len(recipe_rows) == 2, r["stdout"]  # one baseline row per probe


def test_plot_and_ab(runs):
    results, tmp = runs
    assert results["plot_wallclock"]["code"] == 0, results["plot_wallclock"]["stdout"][-2000:]
    assert (tmp / "curves.png").stat().st_size > 1000
    assert results["release_probe_plot"]["code"] == 0, results["release_probe_plot"]["stdout"][-2000:]
    assert (tmp / "probe.png").stat().st_size > 1000
    r = results["neighbor_max_ab"]
    assert r["code"] == 0, r["stdout"][-2000:]
    doc = json.loads(r["stdout"].strip().splitlines()[-1])
    assert doc["max_grad_diff"] < 1e-5 and doc["neighbor_max"]["grad"] > 0


def _docs():
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")),
            *sorted((ROOT / "jax_assembly" / "pretrained").glob("*/README.md"))]


REMOVED_SCRIPTS = {"scripts/hypothesis_selection.py": "c93e1e6", "scripts/pair_eval.py": "c93e1e6"}
"""Scripts of options that were removed, with the last commit that has them: a doc may quote one
when it names that commit."""


def test_docs_name_only_committed_files():
    """Every relative link of the README and docs/, and every docs/results/... or scripts/...
    path they quote, exists (a moved results file cannot leave a figure without its source), or
    is a removed script quoted by a doc that names the commit where it lived."""
    import re
    missing = []
    for doc in _docs():
        text = doc.read_text()
        for path, commit in REMOVED_SCRIPTS.items():
            if path in text and commit not in text:
                missing.append(f"{doc.relative_to(ROOT)}: {path} without the commit {commit} that has it")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if not target.startswith(("http", "#", "mailto:")):
                if not (doc.parent / target.split("#")[0]).exists():
                    missing.append(f"{doc.relative_to(ROOT)}: {target}")
        for m in re.finditer(r"(docs/results/[\w./-]+|scripts/[\w./]+\.(?:py|sh))", text):
            path = m.group(1).rstrip(".,")
            if text[m.end():m.end() + 1] in ("{", "*"):  # a pattern such as reference_{mating,fracture}.json
                continue
            if path in REMOVED_SCRIPTS:
                continue
            if not path.endswith("/") and "NAME" not in path and "MODE" not in path and not (ROOT / path).exists():
                missing.append(f"{doc.relative_to(ROOT)}: {path}")
    assert not missing, missing


def test_results_folders_say_what_is_current():
    results = ROOT / "docs" / "results"
    folders = {p.parent for p in results.rglob("*") if p.is_file() and p.name != "README.md"} - {results}
    for folder in folders:
        if folder.parent.name == "probe":  # probe300/, translation/: described by probe/README.md
            continue
        readme = folder / "README.md"
        assert readme.is_file(), f"{folder.relative_to(ROOT)} has no README"
        text = readme.read_text()
        assert "current" in text or "archived" in text, readme
        for f in folder.iterdir():
            if f.is_file() and f.name != "README.md":
                assert f"`{f.name}`" in text, f"{readme.relative_to(ROOT)} does not list {f.name}"


def test_no_absolute_paths_in_results_meta():
    for path in (ROOT / "docs" / "results").rglob("*.json"):
        doc = json.loads(path.read_text())
        meta = doc.get("meta", {}) if isinstance(doc, dict) else {}
        for key, value in meta.items():
            assert not (isinstance(value, str) and value.startswith("/")), f"{path.relative_to(ROOT)}: meta.{key}"


def test_combine_roots_lists_the_extra_shapes_and_keeps_the_base_splits(tmp_path):
    def root(name, subset, seed, train, val=(), test=()):
        r = tmp_path / name
        for line in train:
            (r / line).mkdir(parents=True)
        for split, lines in (("train", train), ("val", val), ("test", test)):
            if lines or split == "train":
                (r / f"{subset}.{split}.txt").write_text("".join(x + "\n" for x in lines))
        (r / f"{subset}.generator.json").write_text(json.dumps({"seed": seed}))
        return r

    base = root("base", "mating", 0, ["mating/Mug/mug_0000", "mating/Blob/blob_0000"],
                val=["mating/Mug/mug_0001"], test=["mating/Blob/blob_0002"])
    extra = root("extra", "mating1", 1, ["mating1/Blob/blob_0000", "mating1/Shell/shell_0000"])
    out = tmp_path / "mix"
    script = str(SCRIPTS / "shapes" / "combine_roots.py")
    r = subprocess.run([sys.executable, script, str(out), str(base), str(extra), "--repeat-categories", "3"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert (out / "mating.train.txt").read_text().split() == (
        ["mating/Mug/mug_0000"] * 3 + ["mating/Blob/blob_0000", "mating1/Blob/blob_0000", "mating1/Shell/shell_0000"])
    assert (out / "mating.val.txt").read_text() == "mating/Mug/mug_0001\n"
    assert (out / "mating.test.txt").read_text() == "mating/Blob/blob_0002\n"
    assert (out / "mating1" / "Shell" / "shell_0000").is_dir() and (out / "mating" / "Mug").is_dir()
    same_seed = root("again", "mating2", 0, ["mating2/Blob/blob_0000"])
    r = subprocess.run([sys.executable, script, str(tmp_path / "bad"), str(base), str(same_seed)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "seed 0" in r.stderr


def test_geometry_contact_names_a_bad_eval_split(tmp_path):
    script = str(SCRIPTS / "shapes" / "geometry_contact.py")
    r = subprocess.run([sys.executable, script, "--root", str(tmp_path), "--out", str(tmp_path / "r.json"),
                        "--eval", f"{tmp_path}:mating:testfam"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "mating.testfam.txt" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, script, "--root", str(tmp_path), "--out", str(tmp_path / "r.json"),
                        "--eval", "just-a-root"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "ROOT:SUBSET:SPLIT" in r.stderr, r.stderr
    (tmp_path / "mating.test.txt").write_text("")            # a split that lists nothing: refused before training
    r = subprocess.run([sys.executable, script, "--root", str(tmp_path), "--out", str(tmp_path / "r.json"),
                        "--eval", f"{tmp_path}:mating:test"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "lists no samples" in r.stderr, r.stderr


def test_geometry_contact_trains_and_scores_a_tiny_root(tmp_path):
    """Three steps on 4 generated cuts, then the scoring of 2 draws of them: one row with every
    part of every draw and shares that are fractions."""
    root = tmp_path / "tiny"
    subprocess.run([sys.executable, str(ROOT / "bin" / "make-data"), "--task", "mating", "--out", str(root),
                    "--num-shapes", "2", "--cuts-per-shape", "2", "--val-fraction", "0", "--test-fraction", "0",
                    "--workers", "1", "--no-progress"], check=True, capture_output=True, cwd=ROOT)
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, str(SCRIPTS / "shapes" / "geometry_contact.py"), "--root", str(root),
                        "--points", "64", "--steps", "3", "--batch", "2", "--log-every", "1",
                        "--eval", f"{root}:mating:train:2", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["steps"] == 3 and doc["train_samples"] == 4 and len(doc["curve"]) == 3
    assert all(0.0 < c["loss"] < 10.0 for c in doc["curve"])
    (row,) = doc["rows"].values()
    assert row["parts"] == 2 * 4 * 2                          # 2 draws x 4 samples x 2 parts
    for key in ("contact_found", "top_precision", "contact_share"):
        assert 0.0 <= row[key] <= 1.0, (key, row)


def test_register_oracle_removes_or_adds_one_piece():
    """``register_oracle.py --piece``: ``drop`` masks one piece (never the largest) of every sample
    of 3 or more and scores the rest; ``extra`` puts one piece of the next sample, its points and
    poses, into a free slot, which the solve sees and the scores do not."""
    import importlib.util

    import numpy as np
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import bar_samples
    from jax_assembly import metrics
    spec = importlib.util.spec_from_file_location("register_oracle", SCRIPTS / "matching" / "register_oracle.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    b = bar_samples(6, P=4, N=16, seed=0, min_parts=2)
    n = b["mask"].sum(1)
    assert set(n) >= {2, 4} and 3 in n
    largest = np.asarray(metrics.anchor_index(b["points"], b["mask"]))
    pts, mask, R, t, scored, extra = mod.change_pieces(b, "drop", np.random.default_rng(0))
    np.testing.assert_array_equal(mask.sum(1), np.where(n >= 3, n - 1, n))
    np.testing.assert_array_equal(scored, mask)
    assert mask[np.arange(6), largest].all() and (extra == -1).all() and (mask <= b["mask"]).all()
    np.testing.assert_array_equal(pts, b["points"])
    pts, mask, R, t, scored, extra = mod.change_pieces(b, "extra", np.random.default_rng(0))
    np.testing.assert_array_equal(scored, b["mask"])
    for s in range(6):
        if n[s] == 4:
            assert extra[s] == -1 and (mask[s] == b["mask"][s]).all()
            continue
        j, src = extra[s], (s + 1) % 6
        assert j == n[s] and mask[s, j] and not scored[s, j]
        k = [k for k in range(4) if b["mask"][src, k] and np.array_equal(pts[s, j], b["points"][src, k])]
        assert len(k) == 1 and np.array_equal(R[s, j], b["rot"][src, k[0]]) and np.array_equal(t[s, j], b["trans"][src, k[0]])


def test_geometry_contact_cross_head_is_invariant_and_ignores_padding():
    """``geometry_contact.py --cross``: the head whose points attend to the other parts' descriptors
    is invariant to an independent Haar-random rotation and a shift of every part, permuting the
    parts permutes its logits, a padded slot's points change nothing, and its blocks do change the
    logits of a part that has a valid neighbour (against the same descriptors without them)."""
    import importlib.util

    import jax
    import numpy as np
    from scipy.spatial.transform import Rotation
    from jax_assembly.model import matcher as mm
    spec = importlib.util.spec_from_file_location("geometry_contact", SCRIPTS / "shapes" / "geometry_contact.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cfg = mm.MatcherConfig(k=6, channels=4, width=8, dim=8, descriptor="fa")
    params = {k: v for k, v in mm.matcher_init(jax.random.PRNGKey(0), cfg).items()
              if k in {"encoder", "proj", "proj_ln", "saliency"}}
    plain = params
    params = dict(params, xattn=mod.cross_blocks_init(jax.random.PRNGKey(1), cfg, 2))
    rng = np.random.default_rng(0)
    axes = np.array([[1.0, 0.6, 0.3], [0.9, 0.5, 0.2], [0.3, 0.6, 1.0], [0.2, 1.0, 0.5]])   # well-defined PCA frames
    pts = (rng.normal(size=(4, 32, 3)) * axes[:, None]).astype(np.float32)
    mask = np.array([True, True, True, False])
    f = jax.jit(lambda p, m: mod._sample_logits(params, p, m, cfg, 2))
    base = np.asarray(f(pts, mask))
    R = Rotation.random(4, random_state=1).as_matrix().astype(np.float32)
    moved = np.einsum("pij,pnj->pni", R, pts) + rng.normal(size=(4, 1, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(f(moved, mask))[:3], base[:3], atol=2e-3, rtol=2e-3)
    perm = np.array([2, 0, 1, 3])
    np.testing.assert_allclose(np.asarray(f(pts[perm], mask[perm]))[:3], base[perm][:3], atol=1e-4, rtol=1e-4)
    padded = pts.copy()
    padded[3] = rng.normal(size=(32, 3)) * 5.0
    np.testing.assert_allclose(np.asarray(f(padded, mask))[:3], base[:3], atol=1e-5)
    alone = np.asarray(jax.jit(lambda p, m: mod._sample_logits(plain, p, m, cfg, 2))(pts, mask))
    assert np.max(np.abs(alone[:3] - base[:3])) > 1e-3


def test_register_oracle_reads_a_geometry_contact_head(tmp_path):
    """``register_oracle.py --contact HEAD.npz``: the probabilities are the sigmoid of the saved
    head's logits (its cross-attention blocks included, loaded back from the ``.npz``)."""
    import importlib.util

    import jax
    import numpy as np
    from jax_assembly.model import matcher as mm

    def load(name, path):
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    gc = load("geometry_contact", SCRIPTS / "shapes" / "geometry_contact.py")
    ro = load("register_oracle", SCRIPTS / "matching" / "register_oracle.py")
    cfg = mm.MatcherConfig(k=6, channels=4, width=8, dim=8, descriptor="fa")
    params = {k: v for k, v in mm.matcher_init(jax.random.PRNGKey(0), cfg).items()
              if k in {"encoder", "proj", "proj_ln", "saliency"}}
    params["xattn"] = gc.cross_blocks_init(jax.random.PRNGKey(3), cfg, 1)
    path = str(tmp_path / "head.npz")
    mm.save_params(path, params, cfg)
    rng = np.random.default_rng(1)
    pts = (rng.normal(size=(2, 3, 24, 3)) * np.array([1.0, 0.6, 0.3])).astype(np.float32)
    mask = np.array([[True, True, False], [True, True, True]])
    got = np.asarray(ro.contact_weights(path, pts, mask, None, stride=2))
    want = np.asarray(jax.nn.sigmoid(gc._logits(params, pts, mask, cfg, 2)))
    assert got.shape == (2, 3, 24)
    np.testing.assert_allclose(got, want, atol=1e-6)
