"""bin/train and bin/eval end to end on the smoke config (tiny generated data, temp dirs)."""
import json
import os
import subprocess
import sys

import chex
import pytest

from jax_assembly.cli import eval_main, train_main
from jax_assembly.testing import float32_atol

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli")
    workdir = str(base / "run")
    args = ["--config", os.path.join(ROOT, "configs", "smoke.py"), "--workdir", workdir,
            "--set", f"data.root={base / 'data'}", "--no-progress"]
    return base, workdir, args


def _validate(checkpoint):
    """A checkpoint's metrics on the validation batches bin/train evaluates on (its config's
    eval split, sampled with bin/train's seed 12345)."""
    from jax_assembly.train import evaluate, load_checkpoint, summarize
    from jax_assembly.train.data import eval_batches, open_split
    params, cfg = load_checkpoint(checkpoint)
    d = cfg.data
    val = eval_batches(open_split(d, d.eval_split, seed=12345, rotation=d.eval_rotation), d.eval_batch_size,
                       cfg.train.eval_samples)
    return summarize(evaluate(params, cfg, val()))["overall"]


def _assert_same_metrics(got, want):
    """One evaluation written to JSON and repeated: the same float32 means (a few roundings of
    each metric's size; JSON keeps every digit)."""
    assert set(got) == set(want)
    chex.assert_trees_all_close({k: float(v) for k, v in got.items()}, {k: float(v) for k, v in want.items()},
                                rtol=float32_atol(1.0, depth=4, width=32), atol=1e-7)


def test_train_end_to_end_prints_table_and_writes_outputs(run, capsys):
    base, workdir, args = run
    train_main(args)
    out = capsys.readouterr().out
    assert "PA %" in out and "RMSE(R) deg" in out and "overall" in out
    for name in ("metrics.jsonl", "results.json", "config.json"):
        assert os.path.isfile(os.path.join(workdir, name)), name
    recs = [json.loads(l) for l in open(os.path.join(workdir, "metrics.jsonl"))]
    assert {r["split"] for r in recs} == {"train", "val"}
    assert max(r["step"] for r in recs) == 4
    res = json.load(open(os.path.join(workdir, "results.json")))
    assert 0.0 <= res["overall"]["pa"] <= 1.0 and res["per_category"]
    assert os.path.isdir(os.path.join(workdir, "checkpoints", "4"))
    # results.json is the final validation: the step-4 checkpoint evaluated again gives it; the
    # best checkpoint (what bin/eval --workdir reads) is the best validation record's step
    # and gives that record
    final = _validate(os.path.join(workdir, "checkpoints", "4"))
    _assert_same_metrics(res["overall"], final)
    val = [r for r in recs if r["split"] == "val"]
    assert [r["step"] for r in val] == [2, 4]
    best = max(val, key=lambda r: (r["pa"], -r["cd"], -r["step"]))
    from jax_assembly.train.checkpoint import resolve_checkpoint_dir
    assert os.path.basename(resolve_checkpoint_dir(workdir)) == str(best["step"])
    _assert_same_metrics({k: best[k] for k in final}, _validate(workdir))
    # running again finds the finished run and resumes from its last step
    train_main(args)
    assert "resumed from step 4" in capsys.readouterr().out


def test_eval_prints_table_and_writes_json(run, capsys):
    base, workdir, args = run
    if not os.path.isdir(os.path.join(workdir, "checkpoints")):
        train_main(args)
        capsys.readouterr()
    out_json = str(base / "new_folder" / "eval.json")  # a folder that does not exist yet
    eval_main(["--workdir", workdir, "--out", out_json, "--render", "1", "--equivariance"])
    out = capsys.readouterr().out
    assert "PA %" in out and "smoke" in out
    doc = json.load(open(out_json))
    assert set(doc["table"]["overall"]) >= {"RMSE(R) deg", "GD rad", "RMSE(T) x1e-2", "PA %", "CD x1e-3"}
    assert doc["meta"]["split"] == "val" and doc["equivariance"]["num_objects"] > 0
    assert os.path.basename(doc["meta"]["checkpoint_dir"]).isdigit()  # the evaluated step
    renders = os.listdir(str(base / "new_folder" / "renders_val"))
    assert len(renders) == 1 and renders[0].endswith(".png")
    # the numbers are consistent with each other and with the data
    o, n = doc["overall"], doc["num_objects"]
    from jax_assembly.config import from_dict
    from jax_assembly.train.data import open_split
    cfg = from_dict(json.load(open(os.path.join(workdir, "config.json"))))
    assert n["overall"] == len(open_split(cfg.data, "val")) == sum(v for k, v in n.items() if k != "overall")
    assert 0.0 <= o["gd"] <= 3.1416 and o["rmse_r"] >= o["mae_r"] and o["rmse_t"] >= o["mae_t"]
    weighted = sum(doc["per_category"][c]["gd"] * k for c, k in n.items() if c != "overall") / n["overall"]
    assert abs(weighted - o["gd"]) < 1e-5  # objects are averaged, then categories weighted by count
    assert abs(float(doc["table"]["overall"]["GD rad"]) - o["gd"]) < 0.006
    # evaluation is deterministic, and --repeats evaluates every object again with new samples
    eval_main(["--workdir", workdir, "--out", str(base / "eval2.json"), "--repeats", "2"])
    capsys.readouterr()
    doc2 = json.load(open(str(base / "eval2.json")))
    assert doc2["num_objects"]["overall"] == 2 * n["overall"]
    eval_main(["--workdir", workdir, "--out", str(base / "eval3.json")])
    capsys.readouterr()
    assert json.load(open(str(base / "eval3.json")))["overall"] == o


def test_unknown_set_key_is_rejected_clearly():
    res = subprocess.run([sys.executable, os.path.join(ROOT, "bin", "train"), "--set", "model.widht=3"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "unknown config key 'model.widht'" in res.stderr and "model.k" in res.stderr


def test_bad_set_value_is_rejected_clearly(capsys):
    with pytest.raises(SystemExit) as e:
        train_main(["--set", "train.steps=many"])
    assert e.value.code == 2
    assert "bad value for train.steps" in capsys.readouterr().err


def test_max_train_samples_trains_on_that_many_objects(run, capsys):
    base, _, args = run
    from jax_assembly import presets
    from jax_assembly.config import override
    from jax_assembly.train.data import ensure_benchmark, open_split

    d = override(presets.get("smoke"), [f"data.root={base / 'data'}"]).data
    ensure_benchmark(d, progress=False)
    full = open_split(d, "train")
    two = open_split(d, "train", limit=2)
    groups = {r.group for r in two.records}
    assert len(groups) == 2 and len({r.group for r in full.records}) > 2
    assert len(two) == sum(r.group in groups for r in full.records)   # every cut of the two objects
    workdir = str(base / "limited")
    train_main(args[:3] + [workdir] + args[4:] + ["--set", "data.max_train_samples=2", "--set", "train.steps=1",
                                                   "--set", f"data.batch_size={len(two)}"])
    assert f"{len(two)} training /" in capsys.readouterr().out


def test_console_scripts_are_installed_and_point_at_the_cli():
    from importlib.metadata import entry_points
    scripts = {e.name: e for e in entry_points(group="console_scripts") if e.name.startswith("jax-assembly-")}
    assert set(scripts) == {"jax-assembly-train", "jax-assembly-eval", "jax-assembly-assemble",
                            "jax-assembly-make-data", "jax-assembly-bench"}
    for e in scripts.values():
        assert callable(e.load())
    # the interpreter's own scripts folder first: a venv's python run without activating the venv
    # has its scripts there and not on PATH
    exe = os.path.join(os.path.dirname(sys.executable), "jax-assembly-make-data")
    res = subprocess.run([exe if os.path.isfile(exe) else "jax-assembly-make-data", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--task" in res.stdout


def test_config_by_name_from_the_installed_script_outside_the_repository(tmp_path):
    import shutil
    exe = os.path.join(os.path.dirname(sys.executable), "jax-assembly-train")
    exe = exe if os.path.isfile(exe) else shutil.which("jax-assembly-train")
    if not exe:
        pytest.skip("console scripts not installed")
    proc = subprocess.run([exe, "--config", "mating", "--set", "train.steps=12", "--print-config"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["name"] == "mating" and doc["train"]["steps"] == 12 and doc["model"]["encoder"] == "fa"
    proc = subprocess.run([exe, "--config", "no_such_preset"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "unknown preset 'no_such_preset'" in proc.stderr


def test_assemble_a_stored_example_without_a_folder(tmp_path, capsys, monkeypatch):
    from jax_assembly.cli import assemble_main
    monkeypatch.chdir(tmp_path)
    assemble_main(["--example", "mating:1", "--no-picture"])
    out = capsys.readouterr().out
    assert "wrote 2 parts of stored test sample 1 of 'mating'" in out and "checkpoint 'mating'" in out
    assert sorted(os.listdir(tmp_path / "example_mating_1")) == ["part_0.npy", "part_1.npy"]
    poses = json.load(open(tmp_path / "example_mating_1_assembled" / "poses.json"))
    assert len(json.dumps(poses)) > 0 and "part_0.npy" in json.dumps(poses)
    with pytest.raises(SystemExit):
        assemble_main(["--example", "mating:99", "--no-picture"])
    with pytest.raises(SystemExit):
        assemble_main([])  # neither a folder nor --example


def test_incomplete_benchmark_names_the_missing_split_files(tmp_path):
    from jax_assembly import presets
    from jax_assembly.config import override
    from jax_assembly.train.data import ensure_benchmark

    d = override(presets.get("smoke"), [f"data.root={tmp_path}", "data.generate=False", "data.test_fraction=0.2"]).data
    for split in ("train", "val"):
        (tmp_path / f"{d.subset_name}.{split}.txt").write_text("")
    with pytest.raises(FileNotFoundError, match=rf"missing {d.subset_name}\.test\.txt\)") as e:
        ensure_benchmark(d, progress=False)
    assert f"{d.subset_name}.train.txt" not in str(e.value)
