"""Build a tiny Breaking-Bad-layout folder from shapes that jax_assembly's generator never
makes: two asymmetric extruded outlines (trimesh + shapely), each cut in two by 4 random
planes with trimesh's ``slice_plane``. It is the probe's "shapes the project did not
generate" case:

    python scripts/together/make_external_probe.py data/external
    bin/train --config configs/probe.py --workdir runs/probe_external \\
        --set data.root=data/external --set data.subset=external --set data.generate=False
    bin/eval --workdir runs/probe_external --split train --repeats 4 --stability

Layout written: ``ROOT/external/<Category>/<shape>/fractured_<k>/piece_<i>.obj`` and
``ROOT/external.{train,val,test}.txt`` (all three list both shapes: the probe memorises).
"""
import sys
from pathlib import Path

import numpy as np
import trimesh
from shapely.geometry import Polygon

OUTLINES = {
    # an L with a notch, and a lopsided trapezoid with an off-centre hole (no mirror symmetry)
    "Ell": (Polygon([(0, 0), (1.0, 0), (1.0, 0.25), (0.35, 0.25), (0.35, 0.55), (0.2, 0.7), (0, 0.7)]), 0.3),
    "Keystone": (Polygon([(0, 0), (1.0, 0), (0.8, 0.6), (0.1, 0.45)],
                         holes=[[(0.55, 0.15), (0.7, 0.15), (0.65, 0.3), (0.5, 0.3)]]), 0.22),
}


def two_pieces(mesh, rng, tries=50):
    """Cut ``mesh`` by a random plane near its centre; both sides must be single closed solids
    of at least 15 % of the volume."""
    for _ in range(tries):
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        origin = mesh.center_mass + rng.uniform(-0.1, 0.1, 3) * mesh.extents
        parts = [mesh.slice_plane(origin, s * normal, cap=True) for s in (1, -1)]
        if all(p.is_volume and len(p.split(only_watertight=False)) == 1
               and p.volume >= 0.15 * mesh.volume for p in parts):
            return parts
    raise RuntimeError("no acceptable cut")


def main(root):
    root, rng = Path(root), np.random.default_rng(0)
    lines = []
    for category, (outline, height) in OUTLINES.items():
        mesh = trimesh.creation.extrude_polygon(outline, height)
        mesh.apply_translation(-mesh.center_mass)
        shape = root / "external" / category / f"{category.lower()}_0000"
        for k in range(4):
            folder = shape / f"fractured_{k}"
            folder.mkdir(parents=True, exist_ok=True)
            for i, part in enumerate(two_pieces(mesh, rng)):
                part.export(folder / f"piece_{i}.obj")
        lines.append(f"external/{category}/{shape.name}")
    for split in ("train", "val", "test"):
        (root / f"external.{split}.txt").write_text("\n".join(lines) + "\n")
    print(f"wrote {len(lines)} shapes x 4 cuts under {root}")


if __name__ == "__main__":
    if sys.argv[1:2] in (["-h"], ["--help"]):
        print(__doc__)
        raise SystemExit(0)
    main(sys.argv[1] if len(sys.argv) > 1 else "data/external")
