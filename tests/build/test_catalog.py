from pathlib import Path

import numpy as np
import pytest

from packbench.build.catalog import blockout_recipe, get_recipe, parse_angle
from packbench.build.prepare import prepare_dataset
from packbench.datasets.store import load_dataset
from packbench.registry import RegistryError


def test_get_recipe__unknown_lists_known():
    with pytest.raises(RegistryError, match="blockout-v2"):
        get_recipe("nope")


@pytest.mark.slow
@pytest.mark.parametrize("name, categories", [("general", set()), ("kitchen", {"bowl", "board", "fruit"}),
                                              ("abc", None)])
def test_recipe__prepares_a_tiny_subset(name, categories, tmp_path):
    recipe = get_recipe(name)
    shapes, sources = recipe.shapes([], 3, 0)
    rep = prepare_dataset(shapes, tmp_path / name, recipe.prepare_config(), name=name, sources=sources,
                          env_hints=recipe.env_hints, workers=1, progress=False)
    ds = load_dataset(tmp_path / name)
    assert rep.n_shapes == len(ds.objects) >= 3 and ds.manifest["sources"] == sources
    for o in ds.objects:  # bin scale: every object fits the bin and is not a speck
        assert 0.02 < max(o.extents) < 0.9 * 0.30
        assert abs(sum(p.probability for p in o.poses) - 1) < 1e-6
    if categories is not None:
        assert {o.category for o in ds.objects if o.category} == categories
    if name == "kitchen":
        bowl = next(o for o in ds.objects if o.category == "bowl")
        import trimesh

        v, f = ds.load_mesh(bowl.name)
        m = trimesh.Trimesh(v, f)
        assert m.volume < 0.6 * m.convex_hull.volume  # the bowl kept its concavity


def test_general_source__scale_is_the_same_for_a_subset_and_records_it():
    recipe = get_recipe("general")
    a, src_a = recipe.shapes([], 2, 0)
    b, src_b = recipe.shapes([], 5, 0)
    assert src_a[0]["scale"] == pytest.approx(src_b[0]["scale"])
    assert np.allclose(a[0].vertices, b[0].vertices)
    assert a[0].scale == pytest.approx(src_a[0]["scale"])


def test_parse_angle__accepts_numbers_and_pi_expressions_only():
    assert parse_angle("pi/2") == pytest.approx(np.pi / 2) and parse_angle(" 2*pi/3 ") == pytest.approx(2 * np.pi / 3)
    assert parse_angle("pi") == pytest.approx(np.pi) and parse_angle("0.25*pi") == pytest.approx(np.pi / 4)
    assert parse_angle(1.5) == 1.5 and parse_angle(2) == 2.0
    for bad in ("__import__('os').getcwd()", "pi**2", "1+pi", "-pi/2", "pi/0", "0", "tau", "", True, [1.0]):
        with pytest.raises(ValueError):
            parse_angle(bad)


def test_blockout_recipe__refuses_a_dtheta_that_is_not_an_angle_naming_the_recipe_file(tmp_path, monkeypatch):
    import packbench.build.catalog as catalog

    (tmp_path / "blockout.yaml").write_text("env:\n  dtheta: \"(lambda: 1)()\"\n")
    monkeypatch.setattr(catalog, "recipes_dir", lambda: tmp_path)
    with pytest.raises(ValueError, match=r"blockout\.yaml: env\.dtheta: '\(lambda: 1\)\(\)' is not a number"):
        blockout_recipe()
    (tmp_path / "blockout.yaml").write_text("env:\n  dtheta: 2*pi/3\n")
    assert blockout_recipe().env_hints["dtheta"] == pytest.approx(2 * np.pi / 3)


def test_recipes_dir__ships_every_registered_recipe_inside_the_package():
    import packbench
    from packbench.build.catalog import recipes_dir
    from packbench.registry import datasets

    root = recipes_dir()
    assert root.parent == Path(packbench.__file__).parent  # found through the package, not the checkout
    for name in datasets.names():
        assert (root / f"{name}.yaml").is_file(), name
    assert get_recipe("general").env_hints["dg"] == 1  # the file's content, not defaults


def test_recipe__a_missing_recipe_file_is_an_error_naming_it_not_an_empty_recipe(tmp_path, monkeypatch):
    import packbench.build.catalog as catalog
    from packbench.config import ConfigError

    monkeypatch.setattr(catalog, "recipes_dir", lambda: tmp_path)
    with pytest.raises(ConfigError, match=r"general\.yaml: recipe file missing"):
        get_recipe("general")


def test_cli__prepare_with_a_missing_recipe_file_is_one_error_line(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import packbench.build.catalog as catalog
    from packbench.cli import main

    monkeypatch.setattr(catalog, "recipes_dir", lambda: tmp_path)
    res = CliRunner().invoke(main, ["prepare", "general", "--limit", "1"])
    assert res.exit_code == 2 and "general.yaml: recipe file missing" in res.output
    assert "Traceback" not in res.output


def test_blockout_recipe__8_shapes_in_23_axis_aligned_poses_with_the_z_on_its_end(blockout_dataset):
    ds = blockout_dataset
    counts = {o.name: len(o.poses) for o in ds.objects}
    assert counts == {"monocube": 1, "domino": 2, "i3": 2, "square": 2, "v3": 3, "l4": 5, "t4": 4, "z4": 4}
    for o in ds.objects:
        assert np.allclose(sorted(o.extents)[0], 0.059)
        for p in o.poses:
            r = np.asarray(p.transform)[:3, :3]
            assert np.allclose(np.abs(r), np.round(np.abs(r)), atol=1e-9) and np.allclose(np.abs(r).sum(axis=0), 1)
    (end,) = [p for p in ds.object("z4").poses if p.knife_edge]
    assert abs(end.transform[2, 0]) == pytest.approx(1.0) and "knife edge" in end.evidence.note
    assert ds.manifest["config"]["blockout"]["cell_m"] == 0.059 and ds.manifest["name"] == "blockout"


def test_blockout_recipe__cell_edge_is_one_set_away():
    from packbench.build.catalog import get_recipe

    recipe = get_recipe("blockout")
    cfg = recipe.prepare_config({"blockout": {"cell_m": 0.06}})
    shapes, src = recipe.shapes([], None, 0, cfg=cfg)
    assert src[0]["cube_m"] == 0.06
    assert max(float(np.ptp(s.vertices, axis=0).max()) for s in shapes) == pytest.approx(0.18)


# --------------------------------------------------------------------------- scale rule
def _cubes(edges, names=None):
    import trimesh

    from packbench.types import Shape

    out = []
    for i, e in enumerate(edges):
        m = trimesh.creation.box((e, 0.8 * e, 0.6 * e))
        out.append(Shape(names[i] if names else f"c{i}", np.asarray(m.vertices), np.asarray(m.faces)))
    return out


def _extent(s):
    return float(np.ptp(s.vertices, axis=0).max())


def test_scale_config__mode_is_a_checked_choice():
    from click.testing import CliRunner

    from packbench.cli import main
    from packbench.config import ConfigError, PrepareConfig, with_overrides

    assert with_overrides(PrepareConfig(), {"scale": {"mode": "per_object"}}).scale.mode == "per_object"
    with pytest.raises(ConfigError, match="ScaleConfig.mode: 'flat' is not one of auto, per_object, folder, none"):
        with_overrides(PrepareConfig(), {"scale": {"mode": "flat"}})
    r = CliRunner().invoke(main, ["prepare", "general", "--set", "scale.mode=flat"])
    assert r.exit_code == 2 and r.output.strip().startswith("error: ScaleConfig.mode: 'flat' is not one of")
    with pytest.raises(ConfigError, match="draw_low"):
        with_overrides(PrepareConfig(), {"scale": {"draw_low": 2.0}})


def test_scale_source__auto_sizes_mixed_units_per_object_and_warns_naming_the_spread():
    from packbench.build.catalog import scale_source
    from packbench.config import PrepareConfig

    mixed = _cubes([40.0, 60.0, 8.0, 12.0, 0.1, 0.05])  # numbers in mm, cm and m, all read as metres
    lines = []
    out, desc = scale_source(mixed, PrepareConfig(), 0, "--source X", log=lines.append)
    assert desc["scale_mode"] == "per_object" and desc["size_spread"] > 100
    assert len(lines) == 1 and f"spread {desc['size_spread']:.0f}x" in lines[0] and "per_object" in lines[0]
    e = desc["typical_extent_m"]
    for s, src in zip(out, mixed):
        assert 0.6 * e - 1e-9 <= _extent(s) <= 1.4 * e + 1e-9 and _extent(s) < 0.9 * 0.30
        assert s.scale == pytest.approx(_extent(s) / _extent(src))  # recorded per object
    # seeded by (seed, name): the same object gets the same size whatever else is in the folder
    # (all these boxes share one fill ratio, hence one typical extent)
    again, _ = scale_source(mixed[:1] + _cubes([5.0, 0.02], ["x", "y"]), PrepareConfig(), 0, "X", log=lines.append)
    assert _extent(again[0]) == pytest.approx(_extent(out[0]))
    other_seed, _ = scale_source(mixed, PrepareConfig(seed=1), 1, "X", log=lines.append)
    assert [_extent(s) for s in other_seed] != [_extent(s) for s in out]


def test_scale_source__uniform_folder_keeps_one_factor_and_none_keeps_sizes():
    from packbench.build.catalog import bin_scale, scale_source
    from packbench.config import PrepareConfig, with_overrides

    ycb_like = _cubes([0.05, 0.08, 0.12, 0.2])
    lines = []
    out, desc = scale_source(ycb_like, PrepareConfig(), 0, "X", log=lines.append)
    assert desc["scale_mode"] == "folder" and lines == []
    assert desc["scale"] == pytest.approx(bin_scale(ycb_like))
    assert [_extent(s) / _extent(o) for s, o in zip(out, ycb_like)] == pytest.approx([desc["scale"]] * 4)
    cfg = with_overrides(PrepareConfig(), {"scale": {"mode": "none"}})
    out, desc = scale_source(ycb_like, cfg, 0, "X", log=lines.append)
    assert desc["scale_mode"] == "none" and [_extent(s) for s in out] == [_extent(s) for s in ycb_like]


def test_cut_recipe__is_procedural_keeps_sizes_and_counts_instances_by_limit():
    recipe = get_recipe("cut")
    cfg = recipe.prepare_config({"cut": {"n_pieces": 3, "n_instances": 4}})
    shapes, sources = recipe.shapes([], 2, cfg.seed, cfg)
    assert len(shapes) == 6 and sources[0]["generator"] == "cut.voronoi"
    assert {s.provenance["params"]["instance"] for s in shapes} == {0, 1}
    with pytest.raises(ValueError, match="procedural and take no --source"):
        recipe.shapes([Path(".")], None, 0, cfg)
    with pytest.raises(ValueError, match="target_extent_m 0.1: the cut recipes keep the pieces' sizes"):
        recipe.shapes([], None, 0, recipe.prepare_config({"target_extent_m": 0.1}))


def test_cut_config__counts_must_be_integers_and_the_mode_a_known_one():
    from packbench.config import ConfigError

    with pytest.raises(ConfigError, match="n_pieces"):
        get_recipe("cut").prepare_config({"cut": {"n_pieces": 2.5}})
    with pytest.raises(ConfigError, match="'cubes' is not one of planar, voronoi, jigsaw"):
        get_recipe("cut").prepare_config({"cut": {"mode": "cubes"}})


def test_kitchen_recipe__source_bowls_are_sized_like_the_procedural_ones(tmp_path):
    # the user's bowls (ShapeNet's are about a unit across) get a largest extent in 8-18 cm,
    # the procedural bowls' rim diameters; boards and fruit stay as without --source
    import numpy as np
    import trimesh

    from packbench.build.catalog import get_recipe

    for i in range(3):
        trimesh.creation.cylinder(radius=0.5 + 0.1 * i, height=0.4).export(tmp_path / f"b{i}.obj")
    recipe = get_recipe("kitchen")
    shapes, desc = recipe.shapes([tmp_path], 6, 0, recipe.prepare_config())
    bowls = [s for s in shapes if s.category == "bowl"]
    assert [s.name for s in bowls] == ["b0", "b1"]
    assert all(0.08 <= np.ptp(np.asarray(s.vertices), axis=0).max() <= 0.18 for s in bowls)
    assert desc[0] == {"kind": "folder", "role": "bowl", "largest_extent_m": [0.08, 0.18]}
    plain, _ = recipe.shapes([], 6, 0, recipe.prepare_config())
    assert [s.name for s in shapes if s.category != "bowl"] == [s.name for s in plain if s.category != "bowl"]
