"""Benchmark generation in the Breaking Bad layout.

Layout written under ``root``::

    <root>/<subset>/<Category>/<shape_id>/object.obj                 the uncut object
    <root>/<subset>/<Category>/<shape_id>/fractured_<k>/piece_<n>.obj
    <root>/<subset>/<Category>/<shape_id>/fractured_<k>/meta.json
    <root>/<subset>.{train,val,test}.txt                              '<subset>/<Category>/<shape_id>' lines
    <root>/<subset>.generator.json                                   parameters of the run

All meshes are in the object's canonical frame (z up, volume centroid at the origin, largest
bounding-box side 1); pieces are watertight, single connected components, and partition the
object. Subsets: ``mating`` (two-part NSM cuts) and ``fracture`` (multi-part).

Splits are by object, stratified by category: ``val`` (model selection) and ``test``
(reported results) hold objects that ``train`` never sees, not only unseen cuts. The split
fractions do not change any sample file, so a finished benchmark can be re-split by calling
:func:`generate_benchmark` again with other fractions (it only rewrites the split files).

Determinism: every shape and every sample has its own seed derived from ``(seed, task,
category, shape index, k)``, so the same seed gives byte-identical files whatever the number
of workers or the order of completion. Each sample is written into a hidden temporary folder
and renamed into place when complete, so a crash never leaves a half-written sample, and a
rerun skips samples that already exist (resumable). A sample whose cut / fracture attempts
all fail leaves a hidden ``.fractured_<k>.failed`` note with the reason and is not retried
(the same seed would fail again). Concurrent runs into one folder are not supported.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import cuts, fracture, shapes
from . import families as famlib
from .meshutil import atomic_write_text, format_obj, mesh_volume, to_arrays

__all__ = [
    "GENERATOR_VERSION",
    "TASK_VERSIONS",
    "TASKS",
    "DEFAULTS",
    "GenerationReport",
    "plan_shapes",
    "split_shapes",
    "split_benchmark",
    "FAMILY_VERSION",
    "FAMILY_WALLS",
    "generate_benchmark",
]

GENERATOR_VERSION = "1.4"
"""1.1: pieces are judged as written to OBJ and read back (a retry replaces bad ones);
1.2: fracture merging re-partitions by seed groups instead of uniting meshes;
1.3: manifold3d 4 (its meshes differ from 3.x's in vertex order and count), and the canonical
pose is a function of the shape (boxes' sides sorted, brackets upright with an L's longer arm
along x, a stool's first leg on +x: ``shapes.CANONICAL_POSE_RULES``);
1.4: shape families with no category (``families``), their varied cuts and fracture walls, and
held-out families; the categories' samples and splits are those of 1.3, byte for byte."""
TASK_VERSIONS = {"mating": "1.3", "fracture": "1.3"}
"""The generator version each task's category samples were last changed in (recorded in manifests)."""
FAMILY_VERSION = "1.4"
"""The generator version of the family samples (recorded in a manifest that has families)."""
FAMILY_WALLS = {"planar": (0.0, 0.0), "curved": (None, 0.0), "rough": (None, 0.01)}
"""Fracture wall styles of family samples: ``(wall_noise, roughness)``; ``None`` takes the
benchmark's ``wall_noise``. Used round-robin over a shape's samples."""
TASKS = ("mating", "fracture")
DEFAULTS = {
    "mating": {"num_shapes": 280, "cuts_per_shape": 8},
    "fracture": {"num_shapes": 280, "cuts_per_shape": 8},
}
"""Default benchmark sizes per task (20 shapes per category x 14 categories)."""


def _manifold3d_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("manifold3d")
    except PackageNotFoundError:  # a source build without metadata
        return "unknown"


def _tag(text: str) -> int:
    return zlib.crc32(text.encode("utf-8"))


def _shape_id(category: str, index: int) -> str:
    snake = "".join("_" + c.lower() if c.isupper() else c for c in category).lstrip("_")
    return f"{snake}_{index:04d}"


def plan_shapes(num_shapes: int, categories=None, families=(), family_shapes: int = 0
                ) -> list[tuple[str, int, str]]:
    """Shapes of a benchmark: ``[(category, index_within_category, shape_id)]``.

    Shape ``i < num_shapes`` belongs to ``categories[i % C]``, so categories are balanced;
    then ``family_shapes`` shapes of each family in ``families`` follow (the "category" of a
    family shape is its family's name). The categories' shapes do not depend on the families.
    """
    cats = tuple(categories) if categories else shapes.CATEGORIES
    for c in cats:
        shapes.category_builder(c)  # validates the name
    for f in families:
        famlib.resolve_params(f)  # validates the name
    planned = [(cats[i % len(cats)], i // len(cats), _shape_id(cats[i % len(cats)], i // len(cats)))
               for i in range(num_shapes)]
    return planned + [(f, i, _shape_id(f, i)) for f in families for i in range(family_shapes)]


def split_shapes(planned, val_fraction: float, seed: int, test_fraction: float = 0.0, *,
                 stream: str = "split") -> tuple[list, list, list]:
    """Split shapes (not cuts) into ``(train, val, test)``, stratified by category.

    Per category of ``n`` shapes, a seeded permutation gives ``round(val_fraction * n)`` shapes
    to val and the next ``round(test_fraction * n)`` to test; a positive fraction gets at least
    one shape as long as one shape is left for training. The val choice does not depend on
    ``test_fraction``. ``stream`` names the random stream (the families' shapes are split on
    their own, so that adding families leaves the categories' splits as they were).
    """
    if val_fraction < 0 or test_fraction < 0 or val_fraction + test_fraction >= 1:
        raise ValueError(f"need val_fraction, test_fraction >= 0 with a sum below 1, "
                         f"got {val_fraction}, {test_fraction}")
    rng = np.random.default_rng([seed, _tag(stream)])
    train, val, test = [], [], []
    by_cat: dict[str, list] = {}
    for item in planned:
        by_cat.setdefault(item[0], []).append(item)
    for cat in sorted(by_cat):
        items = by_cat[cat]
        n = len(items)
        n_val = int(round(val_fraction * n))
        if val_fraction > 0 and n >= 2:
            n_val = max(n_val, 1)
        n_val = min(n_val, n - 1) if n >= 2 else n_val
        n_test = int(round(test_fraction * n))
        if test_fraction > 0 and n - n_val >= 2:
            n_test = max(n_test, 1)
        n_test = max(0, min(n_test, n - n_val - 1))
        perm = rng.permutation(n)
        role = {int(i): "val" for i in perm[:n_val]}
        role.update({int(i): "test" for i in perm[n_val:n_val + n_test]})
        for i, item in enumerate(items):
            {"val": val, "test": test}.get(role.get(i), train).append(item)
    return train, val, test


def split_benchmark(planned, val_fraction: float, seed: int, test_fraction: float = 0.0,
                    heldout=()) -> dict[str, list]:
    """The split files of a benchmark: ``{"train", "val", "test", "heldout"}`` -> shapes.

    The categories' shapes are split by :func:`split_shapes` exactly as in a benchmark without
    families; the families' shapes are split the same way on a stream of their own. Every
    shape of a name in ``heldout`` (a family or a category of the benchmark) then leaves
    train / val / test for the ``heldout`` split: a whole generator never seen in training.
    The other names' splits do not depend on which are held out.
    """
    names = {c for c, _, _ in planned}
    missing = sorted(set(heldout) - names)
    if missing:
        raise ValueError(f"held-out {missing[0]!r} is not a family or category of this benchmark; "
                         f"choose from {', '.join(sorted(names))}")
    cats = [item for item in planned if not famlib.is_family(item[0])]
    fams = [item for item in planned if famlib.is_family(item[0])]
    parts = [split_shapes(cats, val_fraction, seed, test_fraction)]
    if fams:
        parts.append(split_shapes(fams, val_fraction, seed, test_fraction, stream="split-families"))
    out = {"train": [], "val": [], "test": [], "heldout": []}
    for part in parts:
        for name, items in zip(("train", "val", "test"), part):
            for item in items:
                out["heldout" if item[0] in heldout else name].append(item)
    return out


@dataclass(frozen=True)
class _Job:
    task: str
    subset: str
    category: str
    index: int
    shape_id: str
    k: int
    seed: int
    options: tuple  # sorted (name, value) pairs of task options


@dataclass
class GenerationReport:
    """What a :func:`generate_benchmark` call did."""

    task: str
    root: str
    subset: str
    planned: int = 0
    written: int = 0
    existing: int = 0
    failed: list = field(default_factory=list)  # [(sample_id, reason)]
    seconds: float = 0.0
    train_shapes: int = 0
    val_shapes: int = 0
    test_shapes: int = 0
    heldout_shapes: int = 0

    @property
    def samples_per_second(self) -> float:
        return self.written / self.seconds if self.seconds > 0 else 0.0

    def __str__(self) -> str:
        return (
            f"{self.task}: {self.written} samples written, {self.existing} already present, "
            f"{len(self.failed)} failed, {self.seconds:.1f} s ({self.samples_per_second:.2f} samples/s); "
            f"{self.train_shapes} train / {self.val_shapes} val / {self.test_shapes} test shapes"
            + (f" / {self.heldout_shapes} held-out" if self.heldout_shapes else "")
            + f" under {self.root}/{self.subset}"
        )


_SHAPE_CACHE: dict = {}
_RECORDED_ONLY = ("num_shapes", "val_fraction", "test_fraction", "manifold3d", "heldout", "shape_family",
                  "family_shapes")
"""Manifest entries that change no sample file (a rerun with other values only re-splits or
adds shapes), or that are recorded for the reader (the manifold3d version the meshes were
made with, the family of every shape)."""


def _shape(category: str, index: int, seed: int, family_params=None):
    key = (category, index, seed, family_params)
    if key not in _SHAPE_CACHE:
        _SHAPE_CACHE.clear()
        rng = np.random.default_rng([seed, _tag(category), index])
        if famlib.is_family(category):
            params = dict(dict(family_params or ()).get(category, ()))
            _SHAPE_CACHE[key] = famlib.make_family_shape(category, rng, params)
        else:
            _SHAPE_CACHE[key] = shapes.make_shape(category, rng)
    return _SHAPE_CACHE[key]


def _make_sample(job: _Job, solid):
    """Generate one sample: ``(pieces, meta)`` or ``(None, reason)``."""
    opts = dict(job.options)
    entropy = [job.seed, _tag(job.task), _tag(job.category), job.index, job.k]
    rng = np.random.default_rng(entropy)
    meta = {"sample_seed_entropy": entropy}
    family = famlib.is_family(job.category)
    if job.task == "mating":
        types = opts["family_cut_types"] if family else opts["cut_types"]
        cut_type = types[job.k % len(types)]
        result = cuts.mating_cut(solid, cut_type, rng, max_tries=opts["max_tries"])
        if result is None:
            return None, f"no acceptable {cut_type} cut in {opts['max_tries']} tries"
        meta["cut"] = result.meta
        return result.parts, meta
    wall_noise, roughness, walls = opts["wall_noise"], 0.0, None
    if family:
        walls = opts["family_walls"][job.k % len(opts["family_walls"])]
        noise, roughness = FAMILY_WALLS[walls]
        wall_noise = opts["wall_noise"] if noise is None else noise
    for attempt in range(1, opts["max_tries"] + 1):
        target = int(rng.integers(opts["min_parts"], opts["max_parts"] + 1))
        try:
            result = fracture.fracture(
                solid, target, rng, min_parts=opts["min_parts"], max_parts=opts["max_parts"],
                min_volume_fraction=opts["min_volume_fraction"], wall_noise=wall_noise,
                roughness=roughness,
            )
        except fracture.FractureError:
            continue
        if result is not None:
            pieces, seeds = result
            meta["fracture"] = {
                "method": "sequential-voronoi",
                "target_pieces": target,
                "seeds": seeds.tolist(),
                "wall_noise": wall_noise,
                "min_volume_fraction": opts["min_volume_fraction"],
                "tries": attempt,
            }
            if family:
                meta["fracture"].update({"walls": walls, "roughness": roughness})
            return pieces, meta
    return None, f"no valid fracture in {opts['max_tries']} tries"


def _jsonable(value):
    """Tuples as lists, recursively (family parameters as the manifest and meta.json write them)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    return value


def _run_job(args) -> tuple[str, str, str]:
    """Worker entry point: returns ``(sample_id, status, reason)``."""
    root, job = args
    shape_dir = Path(root) / job.subset / job.category / job.shape_id
    final = shape_dir / f"fractured_{job.k}"
    sample_id = f"{job.subset}/{job.category}/{job.shape_id}/fractured_{job.k}"
    if final.is_dir():
        return sample_id, "existing", ""
    family = famlib.is_family(job.category)
    solid = _shape(job.category, job.index, job.seed, dict(job.options).get("family_params"))
    shape_dir.mkdir(parents=True, exist_ok=True)
    obj_path = shape_dir / "object.obj"
    if not obj_path.exists():
        atomic_write_text(obj_path, format_obj(*to_arrays(solid), header=f"{job.shape_id} canonical frame"))
    pieces, meta = _make_sample(job, solid)
    if pieces is None:  # deterministic: the same seed fails again, so remember it
        atomic_write_text(_failed_marker(shape_dir, job.k), meta + "\n")
        return sample_id, "failed", meta
    tmp = shape_dir / f".tmp-fractured_{job.k}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    records = []
    for n, (verts, faces) in enumerate(pieces):
        name = f"piece_{n}.obj"
        _write_piece(tmp / name, verts, faces, f"{sample_id} piece {n}")
        a, b, c = (verts[faces[:, i]] for i in range(3))
        area = float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
        records.append({"file": name, "volume": mesh_volume(verts, faces), "area": area,
                        "num_faces": int(len(faces))})
    if family:
        meta = {"family": job.category, "canonical_pose": famlib.FAMILY_POSE_RULES[job.category],
                "family_params": _jsonable(dict(dict(dict(job.options)["family_params"])[job.category])),
                **meta}
    meta = {
        "generator": "jax_assembly.data",
        "generator_version": FAMILY_VERSION if family else TASK_VERSIONS[job.task],
        "task": job.task,
        "sample_id": sample_id,
        "category": job.category,
        "shape_id": job.shape_id,
        "seed": job.seed,
        "shape_seed_entropy": [job.seed, _tag(job.category), job.index],
        "frame": "canonical: z up, volume centroid at origin, largest bounding-box side 1",
        "object_volume": float(solid.volume()),
        "num_pieces": len(pieces),
        "pieces": records,
        **meta,
    }
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    os.rename(tmp, final)
    return sample_id, "written", ""


def _failed_marker(shape_dir: Path, k: int) -> Path:
    """File recording that sample ``k`` of a shape could not be generated (and why)."""
    return shape_dir / f".fractured_{k}.failed"


def _write_piece(path, verts, faces, header):
    """Write one piece file (a separate function so tests can inject a crash mid-sample)."""
    path.write_text(format_obj(verts, faces, header=header), encoding="ascii")


def _clean_stale(subset_dir: Path) -> None:
    """Remove temporary sample folders left by a crashed run."""
    if subset_dir.is_dir():
        for tmp in subset_dir.glob("*/*/.tmp-*"):
            shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()


def generate_benchmark(task: str, out, num_shapes: int | None = None, seed: int = 0, *,
                       categories=None, cuts_per_shape: int | None = None, min_parts: int = 2,
                       max_parts: int = 8, val_fraction: float = 0.1, test_fraction: float = 0.2,
                       workers: int | None = None,
                       cut_types=cuts.PAPER_CUT_TYPES, wall_noise: float = 0.02,
                       min_volume_fraction: float = 0.02, max_tries: int | None = None,
                       subset: str | None = None, progress: bool = True,
                       families=(), family_shapes: int = 20, family_params=None, heldout=(),
                       family_cut_types=cuts.CUT_TYPES, family_walls=tuple(FAMILY_WALLS)) -> GenerationReport:
    """Generate (or complete) a benchmark under ``out``; see the module doc for the layout.

    Args:
      task: ``'mating'`` (two-part NSM cuts) or ``'fracture'`` (``min_parts..max_parts`` pieces).
      out: root folder; created if missing.
      num_shapes: number of objects (balanced over ``categories``); default per task in
        :data:`DEFAULTS`.
      seed: master seed; same seed, same files (byte for byte).
      categories: category names (default :data:`jax_assembly.data.shapes.CATEGORIES`).
      cuts_per_shape: samples per object (``fractured_0..K-1``); default per task.
      min_parts, max_parts: piece-count range of ``fracture`` (2..20 supported).
      val_fraction: fraction of shapes (per category) listed in ``<subset>.val.txt``.
      test_fraction: fraction of shapes (per category) listed in ``<subset>.test.txt``; 0
        writes no test split file.
      workers: worker processes (default: the CPU count); 1 runs in-process.
      cut_types: ``mating`` cut types, used round-robin over ``k`` (default: the paper's 4).
      wall_noise: amplitude of the curved fracture walls (0 = planar Voronoi walls).
      min_volume_fraction: smallest ``fracture`` piece, as a fraction of the object's volume.
      max_tries: attempts per sample before it is recorded as failed (default 50 / 10).
      subset: folder name (default: the task name).
      progress: show a tqdm bar.
      families: shape families with no category (:data:`~.families.FAMILIES`) generated beside
        the ``num_shapes`` category shapes (``num_shapes=0``: families only).
      family_shapes: shapes per family.
      family_params: ``{family: {parameter: value}}`` over the defaults of
        :data:`~.families.FAMILY_PARAMS` (validated: ``ValueError`` naming the parameter).
      heldout: families (or categories) whose every shape goes to the ``heldout`` split
        (``<subset>.heldout.txt``) instead of train / val / test.
      family_cut_types: ``mating`` cut types of the family shapes, round-robin over ``k``
        (default: all of :data:`~.cuts.CUT_TYPES`).
      family_walls: ``fracture`` wall styles of the family shapes, round-robin over ``k``
        (:data:`FAMILY_WALLS`: planar, curved, rough).
    Returns a :class:`GenerationReport`; samples that already exist (or are known to fail)
    are skipped, so calling this on a complete benchmark takes about a second and only
    rewrites the split files.
    Raises ``ValueError`` if ``out`` holds a benchmark generated with other parameters.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    if not 2 <= min_parts <= max_parts:
        raise ValueError(f"need 2 <= min_parts <= max_parts, got {min_parts}, {max_parts}")
    for ct in cut_types:
        if ct not in cuts.CUT_TYPES:
            raise ValueError(f"unknown cut type {ct!r}; choose from {', '.join(cuts.CUT_TYPES)}")
    num_shapes = DEFAULTS[task]["num_shapes"] if num_shapes is None else int(num_shapes)
    cuts_per_shape = DEFAULTS[task]["cuts_per_shape"] if cuts_per_shape is None else int(cuts_per_shape)
    subset = subset or task
    root = Path(out).resolve()
    families = tuple(dict.fromkeys(families or ()))
    family_params = dict(family_params or {})
    for f in family_params:
        if f not in families:
            raise ValueError(f"family_params names {f!r}, which is not among the benchmark's families "
                             f"({', '.join(families) or 'none'})")
    resolved = {f: famlib.resolve_params(f, family_params.get(f)) for f in families}  # validates them
    if families and not 1 <= int(family_shapes) <= 10000:
        raise ValueError(f"family_shapes={family_shapes} is not allowed; expected an integer in [1, 10000]")
    if families:
        if task == "mating":
            if not family_cut_types:
                raise ValueError("family_cut_types is empty; choose from " + ", ".join(cuts.CUT_TYPES))
            for ct in family_cut_types:
                if ct not in cuts.CUT_TYPES:
                    raise ValueError(f"unknown family cut type {ct!r}; choose from {', '.join(cuts.CUT_TYPES)}")
        elif not family_walls or any(w not in FAMILY_WALLS for w in family_walls):
            raise ValueError(f"family_walls={list(family_walls)} is not allowed; expected a non-empty subset of "
                             f"{', '.join(FAMILY_WALLS)}")
    planned = plan_shapes(num_shapes, categories, families, int(family_shapes))
    if task == "mating":
        options = {"cut_types": tuple(cut_types), "max_tries": max_tries or 50}
    else:
        options = {"min_parts": min_parts, "max_parts": max_parts, "wall_noise": float(wall_noise),
                   "min_volume_fraction": float(min_volume_fraction), "max_tries": max_tries or 10}
    params = {
        "generator_version": TASK_VERSIONS[task], "task": task, "seed": seed,
        "categories": sorted({c for c, _, _ in planned if not famlib.is_family(c)}),
        "cuts_per_shape": cuts_per_shape,
        **{k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
    }
    if families:  # recorded only when there are families: a category benchmark's manifest is as it was
        fam_key = "family_cut_types" if task == "mating" else "family_walls"
        fam_values = tuple(family_cut_types if task == "mating" else family_walls)
        options.update({fam_key: fam_values, "family_params": tuple(
            (f, tuple(sorted(resolved[f].items()))) for f in sorted(families))})
        params.update({
            "family_generator_version": FAMILY_VERSION, "families": sorted(families),
            "family_params": _jsonable(resolved), fam_key: list(fam_values),
            "canonical_pose": {f: famlib.FAMILY_POSE_RULES[f] for f in sorted(families)},
        })
    params = json.loads(json.dumps(params))
    heldout = tuple(dict.fromkeys(heldout or ()))
    splits = split_benchmark(planned, val_fraction, seed, test_fraction, heldout)  # validates them early
    root.mkdir(parents=True, exist_ok=True)
    manifest = root / f"{subset}.generator.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
        old_params = {k: v for k, v in old.items() if k not in _RECORDED_ONLY}
        if old_params != params:
            diff = sorted(k for k in set(old_params) | set(params) if old_params.get(k) != params.get(k))
            raise ValueError(
                f"{root} already holds a '{subset}' benchmark generated with different parameters "
                f"({', '.join(diff)}); use another --out folder or delete {manifest}"
            )
    recorded = {"num_shapes": num_shapes, "val_fraction": val_fraction, "test_fraction": test_fraction,
                "manifold3d": _manifold3d_version()}
    if families:
        recorded["family_shapes"] = int(family_shapes)
        recorded["shape_family"] = {f"{subset}/{c}/{sid}": c for c, _, sid in planned if famlib.is_family(c)}
    if heldout:
        recorded["heldout"] = list(heldout)
    atomic_write_text(manifest, json.dumps({**params, **recorded}, indent=1, sort_keys=True) + "\n")
    _clean_stale(root / subset)

    opt_items = tuple(sorted(options.items()))
    jobs = [(str(root), _Job(task, subset, c, i, sid, k, seed, opt_items))
            for c, i, sid in planned for k in range(cuts_per_shape)]
    report = GenerationReport(task=task, root=str(root), subset=subset, planned=len(jobs))
    done_shapes = set()
    todo = []
    for item in jobs:  # finished (or known-failed) samples are skipped before any worker starts
        job = item[1]
        shape_dir = root / job.subset / job.category / job.shape_id
        if (shape_dir / f"fractured_{job.k}").is_dir():
            report.existing += 1
            done_shapes.add(f"{job.subset}/{job.category}/{job.shape_id}")
        elif _failed_marker(shape_dir, job.k).is_file():
            reason = _failed_marker(shape_dir, job.k).read_text().strip()
            report.failed.append((f"{job.subset}/{job.category}/{job.shape_id}/fractured_{job.k}", reason))
        else:
            todo.append(item)
    jobs = todo
    chunk = max(1, cuts_per_shape)  # one shape's samples go to one worker (its mesh is cached there)
    workers = max(1, min(workers or os.cpu_count() or 1, -(-len(jobs) // chunk)))
    start = time.perf_counter()
    bar = pool = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=report.planned, initial=report.existing, desc=f"make-data {task}", unit="sample")
    try:
        if workers == 1:
            results = map(_run_job, jobs)
        else:
            pool = mp.get_context("spawn").Pool(workers)
            results = pool.imap(_run_job, jobs, chunksize=chunk)
        for sample_id, status, reason in results:
            if status == "written":
                report.written += 1
            elif status == "existing":
                report.existing += 1
            else:
                report.failed.append((sample_id, reason))
            if status != "failed":
                done_shapes.add(sample_id.rsplit("/", 1)[0])
            if bar is not None:
                bar.update(1)
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.terminate()
    report.seconds = time.perf_counter() - start
    for name, unused in (("test", not test_fraction), ("heldout", not heldout)):
        stale = root / f"{subset}.{name}.txt"
        if unused and stale.exists():
            stale.unlink()
    for name, items in splits.items():
        if (name == "test" and not test_fraction) or (name == "heldout" and not heldout):
            continue
        lines = sorted(f"{subset}/{c}/{sid}" for c, _, sid in items if f"{subset}/{c}/{sid}" in done_shapes)
        atomic_write_text(root / f"{subset}.{name}.txt", "".join(line + "\n" for line in lines))
        setattr(report, f"{name}_shapes", len(lines))
    return report
