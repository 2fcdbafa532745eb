"""On-disk layouts, each turned into an :class:`~jax_assembly.data.dataset.AssemblyDataset`.

* **Breaking Bad** (:func:`load_breaking_bad`): ``<root>/<subset>/<Category>/<shape_id>/
  {fractured,mode}_<k>/piece_<n>.<ext>`` with split files ``<root>/<subset>.<split>.txt`` (or
  ``<root>/data_split/<subset>.<split>.txt``) listing ``<subset>/<Category>/<shape_id>``
  lines. Every ``fractured_*`` / ``mode_*`` folder under a listed shape is one sample.
* **NSM** (:func:`load_nsm`): instance folders each holding part A and part B, either meshes
  (``partA.obj`` / ``partB.obj``; also ``.ply/.stl/.off/.glb``) or point files
  (``partA-pc.csv`` / ``partB-pc.csv`` as written by the NSM generator, or ``.npy`` /
  ``.xyz``); meshes are preferred when both exist. Instances come from a list file (one
  relative folder per line, first comma-separated field, like NSM's data csv) or, without one,
  from every folder under ``root`` that holds a part A file.
* **Plain folders** (:func:`load_fragment_folders`): every folder (``root`` included) that
  directly contains fragment files (meshes or point clouds) is one sample.

:func:`open_dataset` picks the layout of a folder.
"""
from __future__ import annotations

import difflib
import re
from pathlib import Path

from .dataset import AssemblyDataset, SampleRecord, SkipSummary
from .errors import LayoutError, PartCountError, SplitEntryError
from .fragment_files import FRAGMENT_SUFFIXES, MESH_SUFFIXES

__all__ = ["load_breaking_bad", "load_nsm", "load_fragment_folders", "open_dataset"]


def _natural_key(path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", Path(path).name)]


def _fragment_files(folder: Path, suffixes=FRAGMENT_SUFFIXES) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes
             and not p.name.startswith(".")]
    return sorted(files, key=_natural_key)


def _find_split_file(root: Path, subset: str, split: str) -> Path:
    for cand in (root / f"{subset}.{split}.txt", root / "data_split" / f"{subset}.{split}.txt"):
        if cand.is_file():
            return cand
    raise LayoutError(
        f"no split file {subset}.{split}.txt in {root} or {root / 'data_split'}", root / f"{subset}.{split}.txt")


def load_breaking_bad(root, subset: str = "everyday", split: str = "train", **dataset_kwargs) -> AssemblyDataset:
    """Dataset of a Breaking Bad layout split (see the module doc).

    ``dataset_kwargs`` go to :class:`AssemblyDataset` (``num_points``, ``min_parts``,
    ``max_parts``, ``rotation``, ``seed``, ``limit``, ``strict``, ...). A split line that
    matches no folder is reported with the closest existing ``<subset>/<Category>/<shape_id>``
    names; a line without the ``<subset>/`` prefix is also looked up under ``<root>/<subset>``.
    """
    root = Path(root)
    split_file = _find_split_file(root, subset, split)
    strict = dataset_kwargs.get("strict", False)
    skipped = SkipSummary()
    existing = None
    records = []
    for lineno, raw in enumerate(split_file.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip().strip("/")
        if not line or line.startswith("#"):
            continue
        shape_dir = root / line
        if not shape_dir.is_dir() and not line.startswith(subset + "/"):
            shape_dir = root / subset / line
        if not shape_dir.is_dir():
            if existing is None:
                existing = sorted(str(p.relative_to(root)) for p in root.glob(f"{subset}/*/*") if p.is_dir())
            close = difflib.get_close_matches(line, existing, n=3, cutoff=0.5)
            folded = [e for e in existing if e.lower() == line.lower()]
            hint = (f"closest existing: {', '.join(folded or close)}" if (folded or close)
                    else f"{len(existing)} shape folders exist under {root / subset}")
            err = SplitEntryError(f"{split_file}:{lineno}: '{line}' matches no folder under {root}; {hint}",
                                  split_file)
            if strict:
                raise err
            skipped.add(err)
            continue
        samples = sorted((p for p in shape_dir.iterdir() if p.is_dir() and re.fullmatch(r"(fractured|mode)_\d+", p.name)),
                         key=_natural_key)
        if not samples:
            err = SplitEntryError(f"{split_file}:{lineno}: {shape_dir} has no fractured_*/mode_* folders", shape_dir)
            if strict:
                raise err
            skipped.add(err)
            continue
        rel_shape = str(shape_dir.relative_to(root))
        category = shape_dir.parent.name
        for sdir in samples:
            records.append(SampleRecord(f"{rel_shape}/{sdir.name}", category,
                                        tuple(str(p) for p in _fragment_files(sdir, MESH_SUFFIXES)),
                                        rel_shape, str(sdir)))
    if not records and not skipped.total:
        raise LayoutError(f"{split_file} lists no samples", split_file)
    return AssemblyDataset(records, skipped=skipped, name=f"{root}/{subset}.{split}", **dataset_kwargs)


_NSM_MESH = tuple(f"part{{}}{s}" for s in MESH_SUFFIXES)
_NSM_POINTS = ("part{}-pc.csv", "part{}-pc.npy", "part{}.npy", "part{}-pc.xyz", "part{}.xyz", "part{}-pc.ply")


def _nsm_part(folder: Path, which: str):
    for pattern in _NSM_MESH + _NSM_POINTS:
        cand = folder / pattern.format(which)
        if cand.is_file():
            return cand
    return None


def load_nsm(root, list_file=None, **dataset_kwargs) -> AssemblyDataset:
    """Dataset of an NSM-style two-part layout (see the module doc).

    ``list_file``: optional text/csv file, one instance folder (relative to ``root``) per line
    in its first comma-separated field. The category is the first path component of the
    instance folder (relative to ``root``); ``limit`` counts instances.
    """
    root = Path(root)
    strict = dataset_kwargs.get("strict", False)
    skipped = SkipSummary()
    if list_file is not None:
        rels = []
        for raw in Path(list_file).read_text(encoding="utf-8").splitlines():
            field = raw.split(",")[0].strip().strip("/")
            if field and not field.startswith("#"):
                rels.append(field)
    else:
        found = {p.parent for pat in _NSM_MESH + _NSM_POINTS for p in root.rglob(pat.format("A"))}
        rels = sorted(str(d.relative_to(root)) for d in found)
    if not rels:
        raise LayoutError(f"no NSM instances (folders with partA/partB files) under {root}", root)
    records = []
    for rel in rels:
        folder = root / rel
        parts = [_nsm_part(folder, w) for w in "AB"]
        missing = [w for w, p in zip("AB", parts) if p is None]
        if missing:
            err = PartCountError(f"{folder}: missing part {' and '.join(missing)} "
                                 f"(expected partA/partB mesh or -pc.csv/.npy files)", folder)
            if strict:
                raise err
            skipped.add(err)
            continue
        category = Path(rel).parts[0] if rel not in ("", ".") else root.name
        records.append(SampleRecord(f"nsm/{rel}", category, tuple(str(p) for p in parts), rel, str(folder)))
    kwargs = {"min_parts": 2, "max_parts": 2, **dataset_kwargs}
    return AssemblyDataset(records, skipped=skipped, name=f"{root} (NSM)", **kwargs)


def load_fragment_folders(root, **dataset_kwargs) -> AssemblyDataset:
    """Dataset where every folder under ``root`` (``root`` included) that directly holds
    fragment files (meshes or point clouds) is one sample. The category is the first path
    component below ``root`` (``root``'s own name for files directly in it)."""
    root = Path(root)
    folders = [root] + sorted((p for p in root.rglob("*") if p.is_dir()), key=lambda p: str(p))
    records = []
    for folder in folders:
        files = _fragment_files(folder)
        if not files:
            continue
        rel = folder.relative_to(root)
        rel_s = str(rel) if str(rel) != "." else root.name
        category = rel.parts[0] if rel.parts else root.name
        records.append(SampleRecord(rel_s, category, tuple(str(p) for p in files), rel_s, str(folder)))
    if not records:
        raise LayoutError(f"no fragment files ({', '.join(FRAGMENT_SUFFIXES)}) under {root}", root)
    return AssemblyDataset(records, name=str(root), **dataset_kwargs)


def open_dataset(root, subset: str | None = None, split: str = "train", layout: str = "auto",
                 **dataset_kwargs) -> AssemblyDataset:
    """Open ``root`` in the given ``layout`` (``breaking_bad``, ``nsm``, ``folder`` or
    ``auto``: Breaking Bad if a ``<subset>.<split>.txt`` split file exists, else NSM if any
    ``partA`` file exists, else plain folders). Without ``subset``, the only subset with a
    ``<subset>.<split>.txt`` file is used (:class:`LayoutError` if there are several)."""
    root = Path(root)
    if layout == "auto":
        if subset is None:
            names = sorted(p.name[: -len(f".{split}.txt")] for p in root.glob(f"*.{split}.txt"))
            names += sorted(p.name[: -len(f".{split}.txt")] for p in root.glob(f"data_split/*.{split}.txt"))
            if len(names) > 1:
                raise LayoutError(f"{root} holds several subsets ({', '.join(names)}); pass subset=", root)
            subset = names[0] if names else None
        if subset is not None and any(c.is_file() for c in (root / f"{subset}.{split}.txt",
                                                           root / "data_split" / f"{subset}.{split}.txt")):
            layout = "breaking_bad"
        elif any(_nsm_part(p.parent, "A") for p in root.rglob("partA*")):
            layout = "nsm"
        else:
            layout = "folder"
    if layout == "breaking_bad":
        return load_breaking_bad(root, subset or "everyday", split, **dataset_kwargs)
    if layout == "nsm":
        return load_nsm(root, **dataset_kwargs)
    if layout == "folder":
        return load_fragment_folders(root, **dataset_kwargs)
    raise ValueError(f"unknown layout {layout!r}; choose from auto, breaking_bad, nsm, folder")
