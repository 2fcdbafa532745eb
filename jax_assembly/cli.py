"""Command-line entry points (``bin/train``, ``bin/eval``, ``bin/assemble``, ``bin/make-data``; installed
as ``jax-assembly-train`` etc.): argument parsing over library calls."""
from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys

__all__ = ["setup_runtime", "is_preset_name", "resolve_config", "train_main", "eval_main", "assemble_main",
           "make_data_main"]


def _generator_version(dcfg) -> str | None:
    """The generator version recorded in a synthetic benchmark's manifest (None for other data)."""
    import json

    manifest = os.path.join(dcfg.root, f"{dcfg.subset_name}.generator.json")
    try:
        with open(manifest, encoding="utf-8") as fh:
            return json.load(fh).get("generator_version")
    except (OSError, ValueError):
        return None


def setup_runtime(cache_dir: str | None = None):
    """Persistent XLA compilation cache (recompiles only when the program changes) and quiet logs."""
    import jax
    cache_dir = cache_dir or os.environ.get("JAX_ASSEMBLY_CACHE", os.path.expanduser("~/.cache/jax_assembly/xla"))
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    logging.getLogger("absl").setLevel(logging.ERROR)


def is_preset_name(spec: str) -> bool:
    """Whether a ``--config`` value names a preset (``mating``, ``no_te:fracture_paper``)
    rather than a file: no ``.py``, no path separator, and no such file here."""
    head = spec.partition(":")[0]
    return not head.endswith(".py") and os.sep not in head and "/" not in head and not os.path.isfile(head)


def resolve_config(config_path: str | None, assignments, seed: int | None = None):
    """Config file or preset name (or the embedded default), then ``--set`` overrides, then
    ``--seed``. A name (``--config mating``) needs no repository checkout: it is looked up in
    :mod:`jax_assembly.presets` (:func:`jax_assembly.presets.from_spec`)."""
    from .config import load_config_file, override
    from .presets import default_config, from_spec
    if config_path and is_preset_name(config_path):
        config = from_spec(config_path)
    else:
        config = load_config_file(config_path) if config_path else default_config()
    config = override(config, assignments or [])
    if seed is not None:
        config = dataclasses.replace(config, train=dataclasses.replace(config.train, seed=seed))
    return config


def _portable(path):
    """A path for a results file: relative to the working directory when it lies below it (so
    that committed results name no machine's folders), else absolute; a shipped name as is."""
    if not path or not os.path.exists(path):
        return path
    full = os.path.abspath(path)
    rel = os.path.relpath(full)
    return full if rel.startswith(os.pardir) else rel


def _warn(msg: str):
    print(f"warning: {msg}", file=sys.stderr)


def _die(msg: str):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def train_main(argv=None):
    p = argparse.ArgumentParser(prog="bin/train", description="Train the SE(3)-equivariant assembly model. "
                                "With no arguments: the embedded default (small synthetic mating benchmark, "
                                "generated on first use), ending with the results table.")
    p.add_argument("--config", help="a preset name (mating, fracture, mating_paper, probe, no_te:fracture_paper, "
                   "...; see jax_assembly.presets) or a Python config file with get_config(); 'file.py:arg' passes arg")
    p.add_argument("--workdir", help="run directory (default: runs/<config name>); an existing run resumes")
    p.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config entry, e.g. --set train.steps=100 --set model.rot_head=vn")
    p.add_argument("--seed", type=int, help="training seed (train.seed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    args = p.parse_args(argv)
    try:
        config = resolve_config(args.config, args.assignments, args.seed)
    except (KeyError, ValueError, FileNotFoundError, AttributeError, TypeError) as e:
        _die(str(e).strip('"'))
    if args.print_config:
        from .config import to_json
        print(to_json(config))
        return
    setup_runtime()
    from .train import train
    from .train.data import DatasetBatchSource, ensure_benchmark, eval_batches, open_split

    workdir = args.workdir or os.path.join("runs", config.name)
    progress = not args.no_progress
    d, t = config.data, config.train
    ensure_benchmark(d, progress=progress)
    train_ds = open_split(d, "train", seed=t.seed, limit=d.max_train_samples)
    val_ds = open_split(d, d.eval_split, seed=12345, rotation=d.eval_rotation)
    print(f"{config.name}: {len(train_ds)} training / {len(val_ds)} {d.eval_split} samples for evaluation "
          f"({', '.join(train_ds.categories)}); workdir {workdir}")
    source = DatasetBatchSource(train_ds, d.batch_size, prefetch=t.prefetch, azimuth_free=config.loss.azimuth_free)
    try:
        train(config, workdir, source, eval_batches(val_ds, d.eval_batch_size, t.eval_samples), progress=progress)
    except KeyboardInterrupt:
        print("stopped; run the same command again to resume", file=sys.stderr)
        raise SystemExit(130)


def eval_main(argv=None):
    p = argparse.ArgumentParser(prog="bin/eval", description="Evaluate a trained run and print the paper-style table.")
    p.add_argument("--workdir", required=True, help="run directory (its best checkpoint), a checkpoint dir, or a "
                   "shipped checkpoint name")
    p.add_argument("--data", help="dataset root (default: the run's data.root)")
    p.add_argument("--subset", help="subset name (default: the run's)")
    p.add_argument("--layout", help="auto | breaking_bad | nsm | folder")
    p.add_argument("--split", default="val", help="split to evaluate (default: val)")
    p.add_argument("--rotation", help="input rotations: so3 | z | none (default: the run's eval_rotation)")
    p.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                   help="override config entries, e.g. --set data.max_parts=20, or the inference-only "
                   "refinement: --set model.refine_iters=10 --set model.refine_consensus=True")
    p.add_argument("--batch-size", type=int, help="evaluation batch size")
    p.add_argument("--repeats", type=int, default=1,
                   help="evaluate every object this many times, each with fresh points and rotations (default 1)")
    p.add_argument("--out", help="results JSON (default: <workdir>/eval_<split>.json)")
    p.add_argument("--render", type=int, default=0, metavar="K", help="also render K samples to PNG")
    p.add_argument("--equivariance", action="store_true",
                   help="also measure how far the assembly moves when one input part is rotated")
    p.add_argument("--stability", action="store_true",
                   help="also measure how much a part's predicted rotation changes between two independent "
                   "samplings of its surface points (geodesic distance, radians)")
    args = p.parse_args(argv)
    setup_runtime()
    from .config import override
    from .train import evaluate, format_table, load_checkpoint, summarize, summary_json
    from .train.data import eval_batches, open_split

    try:
        params, config = load_checkpoint(args.workdir)
        config = override(config, args.assignments)
    except (FileNotFoundError, KeyError, ValueError) as e:
        _die(str(e).strip('"'))
    d = config.data
    repl = {k: v for k, v in (("root", args.data), ("subset", args.subset), ("layout", args.layout)) if v}
    if repl:
        d = dataclasses.replace(d, generate=False, **repl)
    rotation = args.rotation or d.eval_rotation
    ds = open_split(d, args.split, seed=12345, rotation=rotation)
    bs = args.batch_size or d.eval_batch_size
    result = evaluate(params, config, eval_batches(ds, bs, epochs=args.repeats)(), keep_predictions=args.render > 0)
    summary = summarize(result)
    from .train.checkpoint import resolve_checkpoint_dir
    step_dir = resolve_checkpoint_dir(args.workdir)
    summary["meta"] = {"checkpoint": _portable(args.workdir), "checkpoint_dir": _portable(step_dir),
                       "split": args.split, "rotation": rotation,
                       "data": _portable(d.root), "subset": d.subset_name, "rot_head": config.model.rot_head,
                       "encoder": config.model.encoder, "generator_version": _generator_version(d)}
    if args.equivariance:
        from .train.evaluate import assembly_equivariance
        summary["equivariance"] = assembly_equivariance(params, config, eval_batches(ds, bs)())
        e = summary["equivariance"]
        print(f"rotating one input part moves its assembled points by {e['own_mean']:.2e} on average "
              f"(max {e['own_max']:.2e}); other parts move by at most {e['others_max']:.2e}")
    if args.stability:
        from .train.evaluate import sampling_stability
        other = open_split(d, args.split, seed=54321, rotation=rotation)
        st = sampling_stability(params, config, ds, other, bs)
        summary["stability"] = {k: v for k, v in st.items() if k != "per_part"}
        print(f"two independent samplings of a part change its predicted rotation by {st['median']:.3f} rad "
              f"(median; mean {st['mean']:.3f}, 90th percentile {st['p90']:.3f}) over {st['num_parts']} parts")
    print(format_table(summary, title=f"{config.name} on {d.subset_name}/{args.split} (rotation {rotation})"))
    out = args.out or os.path.join(args.workdir if os.path.isdir(args.workdir) else ".", f"eval_{args.split}.json")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        f.write(summary_json(summary))
    print(f"wrote {out}")
    if args.render:
        from .render import render_assembly_comparison
        rdir = os.path.join(os.path.dirname(out) or ".", f"renders_{args.split}")
        os.makedirs(rdir, exist_ok=True)
        for i in range(min(args.render, len(ds))):
            s = ds.sample(i, 0)
            png = os.path.join(rdir, f"{i:03d}_{s['sample_id'].replace('/', '_')}.png")
            render_assembly_comparison(png, s["points"], s["mask"], result["rot"][i], result["trans"][i],
                                       s["rot"], s["trans"], title=s["sample_id"])
        print(f"rendered {min(args.render, len(ds))} samples to {rdir}")


def write_example(spec: str, out: str | None = None):
    """Write a stored held-out test sample of a shipped checkpoint (``NAME[:I]``) as one
    ``.npy`` point file per part, each part in its random input pose, for ``bin/assemble``.
    Returns the folder and the checkpoint name."""
    import numpy as np
    from .pretrained import pretrained_path
    name, _, index = spec.partition(":")
    i = int(index or 0)
    samples = np.load(os.path.join(os.path.dirname(pretrained_path(name)), "samples.npz"))
    if not 0 <= i < len(samples["points"]):
        raise IndexError(f"{name} stores samples 0..{len(samples['points']) - 1}, not {i}")
    folder = (os.path.normpath(out).rstrip(os.sep) + "_input") if out else f"example_{name}_{i}"
    os.makedirs(folder, exist_ok=True)
    parts = samples["points"][i][samples["mask"][i]]
    for k, pts in enumerate(parts):
        np.save(os.path.join(folder, f"part_{k}.npy"), pts)
    print(f"wrote {len(parts)} parts of stored test sample {i} of {name!r} ({samples['category'][i]}) to {folder}")
    return folder, name


def assemble_main(argv=None):
    p = argparse.ArgumentParser(
        prog="bin/assemble",
        description="Assemble a folder of fragment meshes (obj/ply/stl/off/glb) or point clouds (ply/xyz/npy/csv), "
                    "each in any pose and units. Writes the assembled mesh (parts coloured), each fragment's pose "
                    "in the input units (poses.json) and a before/after picture.")
    p.add_argument("fragments", nargs="?", help="folder of fragment files")
    p.add_argument("--example", metavar="NAME[:I]",
                   help="instead of a folder: held-out test sample I (default 0; 2 per category are stored) of the "
                   "shipped checkpoint NAME (mating or fracture), written first as point files to "
                   "example_NAME_I/ (or --out's folder + '_input'), then assembled with that checkpoint")
    p.add_argument("--checkpoint", help="run directory, checkpoint directory or shipped name (default: the best "
                   "shipped one for the number of fragments: 'mating_object' for two, 'fracture_register' for 3..8)")
    p.add_argument("--out", help="output folder (default: <fragments>_assembled)")
    p.add_argument("--seed", type=int, default=0, help="surface-sampling seed")
    p.add_argument("--no-picture", action="store_true", help="skip the before/after PNG")
    args = p.parse_args(argv)
    if (args.fragments is None) == (args.example is None):
        p.error("give a folder of fragments or --example NAME[:I], not both")
    from .fragments import (AssemblyInputError, assemble_fragments, load_fragment_set, more_parts_hint,
                            small_fragment_warnings, unplaced_warnings, write_outputs)
    if args.example:
        try:
            args.fragments, name = write_example(args.example, args.out)
        except (FileNotFoundError, ValueError, IndexError) as e:
            _die(str(e))
        args.checkpoint = args.checkpoint or name
    try:
        fset = load_fragment_set(args.fragments)
    except AssemblyInputError as e:
        _die(str(e))
    for msg in small_fragment_warnings(fset):
        _warn(msg)
    setup_runtime()
    from .pretrained import best_for
    from .train import load_checkpoint
    name = args.checkpoint or best_for(len(fset.fragments))
    if name is None:
        _die(f"{len(fset.fragments)} fragments: {more_parts_hint(len(fset.fragments))}")
    try:
        params, config = load_checkpoint(name)
    except FileNotFoundError as e:
        _die(str(e))
    try:
        R, t, _, pieces = assemble_fragments(params, config, fset, seed=args.seed)
    except AssemblyInputError as e:
        _die(str(e))
    for msg in unplaced_warnings(pieces or {}):
        _warn(msg)
    out = args.out or os.path.normpath(args.fragments).rstrip(os.sep) + "_assembled"
    paths = write_outputs(out, fset, R, t, checkpoint_name=f"{name} ({config.name})", render=not args.no_picture,
                          pieces=pieces)
    print(f"assembled {len(fset.fragments)} fragments with checkpoint {name!r}:")
    for k, v in paths.items():
        print(f"  {k}: {v}")


_MAKE_DATA_DOC = """Generate a procedural shape-assembly benchmark in the Breaking Bad layout.

Examples:
  bin/make-data --task mating --out data/synthetic --num-shapes 280 --seed 0
  bin/make-data --task fracture --out data/synthetic --min-parts 2 --max-parts 8
  bin/make-data --task mating --out data/families --families Primitives Revolved Extruded Blob Shell Joined \\
      --heldout Shell Joined        # the 14 categories plus six families; two families held out
"""


def _families_epilog() -> str:
    from jax_assembly.data.families import FAMILIES, FAMILY_DOCS, FAMILY_PARAMS, FAMILY_POSE_RULES

    lines = ["shape families (--families; no category, canonical pose rule in brackets; "
             "--family-param Family.name=value):"]
    for name in FAMILIES:
        params = ", ".join(f"{k}={','.join(v.default)} (of {','.join(v.choices)})" if v.choices
                           else f"{k}={v.default} ({v.lo:g}..{v.hi:g})" for k, v in FAMILY_PARAMS[name].items())
        lines.append(f"  {name:<11} {FAMILY_DOCS[name]} [pose: {FAMILY_POSE_RULES[name]}]")
        lines.append(f"  {'':<11}   {params}")
    return "\n".join(lines)


def make_data_main(argv=None):
    """``bin/make-data``: generate a procedural benchmark in the Breaking Bad layout."""
    from jax_assembly.data import generate as gen
    from jax_assembly.data.cuts import CUT_TYPES, PAPER_CUT_TYPES
    from jax_assembly.data.shapes import CATEGORIES

    from jax_assembly.data.families import FAMILIES, parse_family_params

    p = argparse.ArgumentParser(prog="bin/make-data", description=_MAKE_DATA_DOC, epilog=_families_epilog(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=gen.TASKS, required=True,
                   help="mating: two-part NSM cuts; fracture: multi-part pieces")
    p.add_argument("--out", required=True, help="dataset root folder (created if missing)")
    p.add_argument("--num-shapes", type=int, default=None,
                   help="category objects, balanced over categories (default: mating %d, fracture %d)"
                   % (gen.DEFAULTS["mating"]["num_shapes"], gen.DEFAULTS["fracture"]["num_shapes"]))
    p.add_argument("--seed", type=int, default=0, help="master seed (same seed, same files)")
    p.add_argument("--min-parts", type=int, default=2, help="fracture: fewest pieces (default 2)")
    p.add_argument("--max-parts", type=int, default=8, help="fracture: most pieces, up to 20 (default 8)")
    p.add_argument("--cuts-per-shape", type=int, default=None,
                   help="samples per object (default: mating %d, fracture %d)"
                   % (gen.DEFAULTS["mating"]["cuts_per_shape"], gen.DEFAULTS["fracture"]["cuts_per_shape"]))
    p.add_argument("--val-fraction", type=float, default=0.1,
                   help="fraction of shapes (per category) in the val split, for model selection (default 0.1)")
    p.add_argument("--test-fraction", type=float, default=0.2,
                   help="fraction of shapes (per category) in the test split, for reported results; 0 for none "
                   "(default 0.2)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: CPU count)")
    p.add_argument("--categories", nargs="+", default=None, choices=CATEGORIES, metavar="CATEGORY",
                   help="subset of: " + " ".join(CATEGORIES))
    p.add_argument("--cut-types", nargs="+", default=list(PAPER_CUT_TYPES), choices=CUT_TYPES,
                   help="mating cut types, used round-robin (default: the paper's four)")
    p.add_argument("--wall-noise", type=float, default=0.02,
                   help="fracture: amplitude of curved fracture walls, 0 for planar (default 0.02)")
    p.add_argument("--min-volume-fraction", type=float, default=0.02,
                   help="fracture: smallest piece as a fraction of the object volume (default 0.02)")
    p.add_argument("--families", nargs="+", default=[], choices=FAMILIES, metavar="FAMILY",
                   help="shape families with no category generated beside the categories' shapes "
                   "(--num-shapes 0: families only): " + " ".join(FAMILIES))
    p.add_argument("--family-shapes", type=int, default=20, help="shapes per family (default 20)")
    p.add_argument("--family-param", action="append", default=[], metavar="FAMILY.NAME=VALUE",
                   help="a family parameter, e.g. Blob.amplitude=0.4 or Primitives.kinds=box,sphere (repeatable)")
    p.add_argument("--heldout", nargs="+", default=[], metavar="NAME",
                   help="families (or categories) whose every shape goes to <subset>.heldout.txt, none to "
                   "train/val/test: a generator never seen in training")
    p.add_argument("--family-cut-types", nargs="+", default=list(CUT_TYPES), choices=CUT_TYPES,
                   help="mating cut types of the family shapes, round-robin (default: all five)")
    p.add_argument("--family-walls", nargs="+", default=list(gen.FAMILY_WALLS), choices=tuple(gen.FAMILY_WALLS),
                   help="fracture walls of the family shapes, round-robin (default: planar curved rough)")
    p.add_argument("--subset", default=None, help="subset folder name (default: the task name)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    try:
        family = dict(families=a.families, family_shapes=a.family_shapes, family_params=parse_family_params(
            a.family_param), heldout=a.heldout, family_cut_types=a.family_cut_types, family_walls=a.family_walls)
        report = gen.generate_benchmark(
            a.task, a.out, a.num_shapes, a.seed, categories=a.categories, cuts_per_shape=a.cuts_per_shape,
            min_parts=a.min_parts, max_parts=a.max_parts, val_fraction=a.val_fraction,
            test_fraction=a.test_fraction, workers=a.workers,
            cut_types=a.cut_types, wall_noise=a.wall_noise, min_volume_fraction=a.min_volume_fraction,
            subset=a.subset, progress=not a.no_progress, **family,
        )
    except ValueError as exc:
        p.error(str(exc))
    print(report)
    for sample_id, reason in report.failed[:10]:
        print(f"  failed {sample_id}: {reason}")
    return 0
