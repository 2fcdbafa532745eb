"""Shape families with no category: determinism, watertight pieces that partition the shape,
the canonical-pose rule "none", clear parameter errors, held-out-family splits, and a tiny
benchmark of families through the existing loader."""
import json
from pathlib import Path

import manifold3d as mf
import numpy as np
import pytest
import trimesh

from jax_assembly.data import families as fam
from jax_assembly.data import fracture as fr
from jax_assembly.data import generate as gen
from jax_assembly.data import load_breaking_bad
from jax_assembly.data.meshutil import read_obj, to_arrays, volume_centroid

COARSE = {  # few facets: cheap shapes that still exercise every builder's booleans
    "Primitives": {"count": 3, "segments": 8},
    "Revolved": {"segments": 12, "knots": 4},
    "Extruded": {"segments": 8, "vertices": 6},
    "Blob": {"subdivisions": 2},
    "Shell": {"segments": 12},
    "Joined": {"segments": 8},
}
MAX_PARTS = 4


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def test_every_family_has_coarse_test_parameters_and_a_doc():
    assert set(COARSE) == set(fam.FAMILIES) == set(fam.FAMILY_DOCS) == set(fam.FAMILY_PARAMS)


@pytest.mark.parametrize("family", fam.FAMILIES)
def test_family_shape_is_deterministic_by_seed_and_normalised(family):
    a = to_arrays(fam.make_family_shape(family, np.random.default_rng([4, 0]), COARSE[family]))
    b = to_arrays(fam.make_family_shape(family, np.random.default_rng([4, 0]), COARSE[family]))
    c = to_arrays(fam.make_family_shape(family, np.random.default_rng([4, 1]), COARSE[family]))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[0].shape != c[0].shape or not np.allclose(a[0], c[0])
    verts, faces = a
    mesh = trimesh.Trimesh(verts, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # normalised where it was built (largest side 1), then turned: its bounding box still holds a
    # segment of length 1 and lies in the turned unit-side box, so 1/sqrt(3) <= largest side <= sqrt(3)
    assert 3 ** -0.5 - 1e-9 <= (verts.max(0) - verts.min(0)).max() <= 3 ** 0.5 + 1e-9
    np.testing.assert_allclose(volume_centroid(verts, faces), 0.0, atol=1e-9)


@pytest.mark.parametrize("family", fam.FAMILIES)
def test_bad_family_parameters_are_clear_errors(family):
    rng = np.random.default_rng(0)
    spec = fam.FAMILY_PARAMS[family]
    with pytest.raises(ValueError, match=f"{family}: unknown parameter 'nonsense'; allowed: {', '.join(spec)}"):
        fam.make_family_shape(family, rng, {"nonsense": 1})
    for name, p in spec.items():
        bad = ("teapot",) if p.choices else p.hi + 1
        allowed = ("subset of " + ", ".join(p.choices)) if p.choices else f"in [{p.lo:g}, {p.hi:g}]"
        with pytest.raises(ValueError, match=rf"{family}: parameter '{name}'=.* not allowed; expected .*"
                                             + allowed.replace("[", r"\[").replace("]", r"\]")):
            fam.make_family_shape(family, rng, {name: bad})
    with pytest.raises(ValueError, match="unknown family 'Teapot'; choose from Primitives"):
        fam.make_family_shape("Teapot", rng)


def test_family_parameter_strings_parse_and_validate():
    got = fam.parse_family_params(["Blob.amplitude=0.4", "Primitives.kinds=box, sphere", "Primitives.count=3"])
    assert got == {"Blob": {"amplitude": 0.4}, "Primitives": {"kinds": ("box", "sphere"), "count": 3.0}}
    assert fam.resolve_params("Primitives", got["Primitives"])["count"] == 3
    for item, msg in (("Blob.amplitude", "expected Family.name=value"), ("Blob.amplitude=big", "'amplitude'='big'"),
                      ("Blob.size=1", "Blob: unknown parameter 'size'"), ("Primitives.count=2.5", "'count'=2.5"),
                      ("Joined.joints=Z", "subset of L, T, Y")):
        with pytest.raises(ValueError, match=msg):
            fam.parse_family_params([item])


def test_rough_walls_partition_the_solid_and_are_not_the_curved_ones():
    solid = mf.Manifold.cube((1.0, 0.8, 0.6), center=True)
    kw = dict(min_parts=2, max_parts=4, min_volume_fraction=0.02, wall_noise=0.02)
    curved, _ = fr.fracture(solid, 3, np.random.default_rng(6), **kw)
    rough, _ = fr.fracture(solid, 3, np.random.default_rng(6), roughness=0.01, **kw)
    vols = [trimesh.Trimesh(v, f, process=False).volume for v, f in rough]
    np.testing.assert_allclose(sum(vols), solid.volume(), rtol=1e-9)
    # the fine octave lies on top of the same smooth walls: more facets, and other vertices
    assert sum(len(f) for _, f in rough) > sum(len(f) for _, f in curved)


# ----------------------------------------------------------------------------- a tiny benchmark
@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("families")
    common = dict(seed=2, categories=["Box"], families=fam.FAMILIES, family_shapes=1, family_params=COARSE,
                  cuts_per_shape=1, val_fraction=0.0, test_fraction=0.0, heldout=["Blob", "Shell"], workers=1,
                  progress=False)
    reports = {
        "mating": gen.generate_benchmark("mating", root, 1, **common),
        "fracture": gen.generate_benchmark("fracture", root, 1, min_parts=2, max_parts=MAX_PARTS,
                                           family_walls=("rough",), **common),
    }
    return root, reports


def test_family_pieces_are_watertight_and_their_volumes_sum_to_the_whole(bench):
    """Tolerance: a file stores 8 significant digits, so a coordinate below 10^e in magnitude
    moves by at most 0.5 * 10^(e - 8) (5e-9 below 1, 5e-8 below 10), and a closed mesh's volume by
    at most that times its area: the pieces' sum and the object differ by at most that times
    (pieces' area + object's area). Boolean debris below CRUMB_FRACTION of the volume is dropped,
    at most one per piece: max_parts * 1e-6 * V more. The bound is 2e-6 of the volume or more;
    over 144 samples of the six families at their default parameters (2 shapes x 6 samples x 2
    tasks) the largest error was 5.8e-7 of the volume, a fracture whose seams left debris."""
    root, reports = bench
    assert all(not r.failed for r in reports.values())
    seen = set()
    for obj in root.glob("*/*/*/object.obj"):
        family = obj.parent.parent.name
        whole = trimesh.Trimesh(*read_obj(obj), process=False)
        for sdir in obj.parent.glob("fractured_*"):
            meta = json.loads((sdir / "meta.json").read_text())
            vols, areas = [], []
            for record in meta["pieces"]:
                mesh = trimesh.Trimesh(*read_obj(sdir / record["file"]), process=False)
                assert mesh.is_watertight and mesh.is_winding_consistent and mesh.body_count == 1, sdir
                vols.append(mesh.volume)
                areas.append(mesh.area)
            digit = 0.5 * 10.0 ** (np.floor(np.log10(np.abs(whole.vertices).max())) + 1 - 8)
            bound = digit * (sum(areas) + whole.area) + len(vols) * fr.CRUMB_FRACTION * whole.volume
            assert abs(sum(vols) - whole.volume) <= bound, (sdir, sum(vols), whole.volume, bound)
            if family in fam.FAMILIES:
                assert meta["family"] == family and meta["canonical_pose"] == "none"
                assert meta["generator_version"] == gen.FAMILY_VERSION
                if meta["task"] == "fracture":
                    assert 2 <= len(vols) <= MAX_PARTS and meta["fracture"]["walls"] == "rough"
                else:
                    assert len(vols) == 2 and meta["cut"]["cut_type"] == gen.cuts.CUT_TYPES[0]
                seen.add((meta["task"], family))
            else:
                assert "family" not in meta and "canonical_pose" not in meta
    assert seen == {(t, f) for t in ("mating", "fracture") for f in fam.FAMILIES}


def test_manifest_records_families_pose_rule_and_each_shapes_family(bench):
    root, _ = bench
    for task in ("mating", "fracture"):
        manifest = json.loads((root / f"{task}.generator.json").read_text())
        assert manifest["families"] == sorted(fam.FAMILIES) and manifest["categories"] == ["Box"]
        assert manifest["canonical_pose"] == {f: "none" for f in fam.FAMILIES}
        assert manifest["family_params"]["Blob"] == {**{k: p.default for k, p in fam.FAMILY_PARAMS["Blob"].items()},
                                                     "subdivisions": 2}
        assert manifest["shape_family"] == {f"{task}/{f}/{gen._shape_id(f, 0)}": f for f in fam.FAMILIES}
        assert manifest["heldout"] == ["Blob", "Shell"]


def test_heldout_split_holds_out_exactly_the_named_families(bench):
    root, _ = bench
    for task in ("mating", "fracture"):
        lines = {s: (root / f"{task}.{s}.txt").read_text().split() for s in ("train", "heldout")}
        assert {ln.split("/")[1] for ln in lines["heldout"]} == {"Blob", "Shell"}
        assert {ln.split("/")[1] for ln in lines["train"]} == set(fam.FAMILIES) - {"Blob", "Shell"} | {"Box"}
    # on a larger plan: held-out names leave train/val/test whole; every other split is unchanged
    planned = gen.plan_shapes(28, ["Mug", "Box"], ("Blob", "Shell", "Joined"), 10)
    plain = gen.split_benchmark(planned, 0.1, seed=0, test_fraction=0.2)
    held = gen.split_benchmark(planned, 0.1, seed=0, test_fraction=0.2, heldout=("Shell", "Mug"))
    assert sorted(held["heldout"]) == sorted(p for p in planned if p[0] in ("Shell", "Mug"))
    for name in ("train", "val", "test"):
        assert held[name] == [p for p in plain[name] if p[0] not in ("Shell", "Mug")]
        assert not any(p[0] in ("Shell", "Mug") for p in held[name])
    # the categories are split exactly as in a benchmark without families
    cats_only = gen.split_shapes(gen.plan_shapes(28, ["Mug", "Box"]), 0.1, seed=0, test_fraction=0.2)
    for name, items in zip(("train", "val", "test"), cats_only):
        assert [p for p in plain[name] if p[0] in ("Mug", "Box")] == items
    with pytest.raises(ValueError, match="held-out 'Ring' is not a family or category of this benchmark"):
        gen.split_benchmark(planned, 0.1, seed=0, heldout=("Ring",))


def test_category_samples_are_unchanged_by_adding_families(bench, tmp_path):
    root, _ = bench
    gen.generate_benchmark("mating", tmp_path, 1, seed=2, categories=["Box"], cuts_per_shape=1, val_fraction=0.0,
                           test_fraction=0.0, workers=1, progress=False)
    alone = {k: v for k, v in _files(tmp_path).items() if k.startswith("mating/")}
    mixed = {k: v for k, v in _files(root).items() if k.startswith("mating/Box/")}
    assert alone and alone == mixed
    assert "families" not in json.loads((tmp_path / "mating.generator.json").read_text())


def test_family_benchmark_loads_through_the_existing_loader(bench):
    root, _ = bench
    for task, max_parts in (("mating", 2), ("fracture", MAX_PARTS)):
        for split, names in (("train", set(fam.FAMILIES) - {"Blob", "Shell"} | {"Box"}), ("heldout", {"Blob", "Shell"})):
            ds = load_breaking_bad(root, task, split, num_points=64, max_parts=max_parts, seed=1)
            assert set(ds.categories) == names and not ds.skipped.total
            for i in range(len(ds)):
                s = ds.sample(i, epoch=0, with_canonical=True)
                n = int(s["num_parts"])
                reposed = np.einsum("pij,pnj->pni", s["rot"][:n], s["points"][:n]) + s["trans"][:n, None]
                np.testing.assert_allclose(reposed, s["canonical"][:n], atol=1e-5)


def test_bad_benchmark_family_options_are_clear_errors(tmp_path):
    kw = dict(workers=1, progress=False)
    with pytest.raises(ValueError, match="unknown family 'Teapot'"):
        gen.generate_benchmark("mating", tmp_path, 0, families=["Teapot"], **kw)
    with pytest.raises(ValueError, match="Blob: parameter 'amplitude'=9"):
        gen.generate_benchmark("mating", tmp_path, 0, families=["Blob"], family_params={"Blob": {"amplitude": 9}}, **kw)
    with pytest.raises(ValueError, match="family_params names 'Shell', which is not among"):
        gen.generate_benchmark("mating", tmp_path, 0, families=["Blob"], family_params={"Shell": {}}, **kw)
    with pytest.raises(ValueError, match="family_walls=.*expected a non-empty subset of planar, curved, rough"):
        gen.generate_benchmark("fracture", tmp_path, 0, families=["Blob"], family_walls=("jagged",), **kw)
    with pytest.raises(ValueError, match="unknown family cut type 'zigzag'"):
        gen.generate_benchmark("mating", tmp_path, 0, families=["Blob"], family_cut_types=("zigzag",), **kw)
    with pytest.raises(ValueError, match="held-out 'Shell' is not a family or category"):
        gen.generate_benchmark("mating", tmp_path, 0, families=["Blob"], heldout=["Shell"], **kw)
    assert not list(tmp_path.iterdir())  # every check runs before anything is written


def test_make_data_help_names_the_families_and_bad_parameters_exit_clearly(capsys, tmp_path):
    from jax_assembly.cli import make_data_main

    with pytest.raises(SystemExit) as done:
        make_data_main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    for name in fam.FAMILIES:
        assert f"  {name} " in text and fam.FAMILY_DOCS[name] in text
    assert "[pose: none]" in text and "amplitude=0.25 (0..0.6)" in text
    for argv, msg in ((["--family-param", "Blob.amplitude=2"], "Blob: parameter 'amplitude'=2.0 is not allowed"),
                      (["--heldout", "Shell"], "held-out 'Shell' is not a family or category")):
        with pytest.raises(SystemExit) as bad:
            make_data_main(["--task", "mating", "--out", str(tmp_path), "--families", "Blob", "--no-progress"] + argv)
        assert bad.value.code == 2 and msg in capsys.readouterr().err


def test_data_config_families_reach_the_generator():
    from jax_assembly.config import Config, override
    from jax_assembly.train.data import family_options

    assert family_options(Config().data) == {}  # a config without families generates what it did before
    cfg = override(Config(), ["data.families=Blob,Shell", "data.heldout_families=Shell",
                              "data.family_params=Blob.amplitude=0.4", "data.family_shapes=3"])
    assert family_options(cfg.data) == {"families": ("Blob", "Shell"), "family_shapes": 3,
                                        "family_params": {"Blob": {"amplitude": 0.4}}, "heldout": ("Shell",)}
    with pytest.raises(ValueError, match="data.family_params is set but data.families names no family"):
        family_options(override(Config(), ["data.family_params=Blob.amplitude=0.4"]).data)


@pytest.mark.parametrize("base", ["ellipsoid", "box", "cylinder"])
def test_shell_walls_are_at_least_their_thickness(base):
    """Rays from the cavity's centre cross the wall from the cavity to the outside: every such
    crossing (but those leaving through the opening's rim) is at least ``thickness`` long, and
    normalisation keeps the scale (largest side 1)."""
    params = {"thickness": 0.05, "bases": (base,), "segments": 16}
    built = fam._shell(np.random.default_rng(3), **fam.resolve_params("Shell", params))
    final = fam.make_family_shape("Shell", np.random.default_rng(3), params)
    np.testing.assert_allclose(final.volume(), built.volume(), rtol=1e-9)
    mesh = trimesh.Trimesh(*to_arrays(built), process=False)
    dirs = np.random.default_rng(0).standard_normal((400, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    locs, rays, _ = mesh.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=True)
    top = mesh.vertices[:, 2].max()  # the opening's plane: a ray leaving through the rim is cut short
    crossings = 0
    for r in range(len(dirs)):
        hits = locs[rays == r]
        d = np.linalg.norm(hits, axis=1)
        if len(d) == 2 and abs(hits[np.argmax(d), 2] - top) > 1e-9:  # through the wall, not the rim
            assert d.max() - d.min() >= 0.05 * (1 - 1e-6), (r, d)
            crossings += 1
    assert crossings > 100


def test_generation_cost_counts_what_it_generated():
    from jax_assembly.data.cost import measure

    result = measure(shapes_per_family=1, cuts_per_shape=2, names=["Joined"], wall_shapes=0, log=lambda _: None)
    assert [(r["name"], r["task"], r["shapes"], r["samples_written"] + r["samples_failed"]) for r in result["rows"]] == [
        ("Joined", "mating", 1, 2), ("Joined", "fracture", 1, 2)]
    for r in result["rows"]:
        assert r["samples_per_second"] > 0 and r["seconds"] > 0 and r["seconds_per_shape_draw"] > 0
    assert result["fracture_walls"] == [] and result["machine"]["cpus"] >= 1
