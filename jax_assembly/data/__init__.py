"""Data subsystem: procedural shapes, NSM cuts, multi-part fractures, benchmark writer, loaders.

Main entry points:

* :func:`generate_benchmark` - write a ``mating`` / ``fracture`` benchmark in the Breaking Bad
  layout (resumable, deterministic, parallel).
* :func:`load_breaking_bad`, :func:`load_nsm`, :func:`load_fragment_folders`,
  :func:`open_dataset` - build an :class:`AssemblyDataset` whose ``batches()`` yield the batch
  contract (``points``, ``mask``, ``rot``, ``trans``, ``num_parts``, ``category``,
  ``sample_id``).
* :func:`read_fragment` - read one mesh or point-cloud fragment file.
* :func:`make_shape` (the 14 categories) and :func:`make_family_shape` (the shape families
  with no category, :data:`FAMILIES`) - draw one watertight solid.

Modules: ``errors`` (the exceptions), ``fragment_files`` (reading, sampling, the mesh cache),
``dataset`` (:class:`AssemblyDataset`: per-epoch poses and batches), ``layouts`` (the folder
layouts), and the generator's ``shapes``, ``families``, ``cuts``, ``fracture``, ``generate``,
``meshutil`` (and ``cost``, its samples-per-second measurement).

The package is pure numpy / trimesh / manifold3d and never imports model or training code.
"""
from .generate import DEFAULTS, GENERATOR_VERSION, TASKS, GenerationReport, generate_benchmark
from .dataset import ROTATION_MODES, AssemblyDataset, SampleRecord, SkipSummary, random_rotations
from .errors import DataError, DataWarning, LayoutError, MeshError, PartCountError, SplitEntryError
from .fragment_files import FRAGMENT_SUFFIXES, MESH_SUFFIXES, POINT_SUFFIXES, Fragment, read_fragment, sample_fragment
from .layouts import load_breaking_bad, load_fragment_folders, load_nsm, open_dataset
from .shapes import CATEGORIES, make_shape
from .families import FAMILIES, make_family_shape

__all__ = [
    "AssemblyDataset",
    "FRAGMENT_SUFFIXES",
    "MESH_SUFFIXES",
    "POINT_SUFFIXES",
    "ROTATION_MODES",
    "SampleRecord",
    "CATEGORIES",
    "FAMILIES",
    "DEFAULTS",
    "DataError",
    "DataWarning",
    "Fragment",
    "GENERATOR_VERSION",
    "GenerationReport",
    "LayoutError",
    "MeshError",
    "PartCountError",
    "SkipSummary",
    "SplitEntryError",
    "TASKS",
    "generate_benchmark",
    "load_breaking_bad",
    "load_fragment_folders",
    "load_nsm",
    "make_shape",
    "make_family_shape",
    "open_dataset",
    "random_rotations",
    "read_fragment",
    "sample_fragment",
]
