import numpy as np
import pytest

from packbench.datasets.catalog import get_recipe
from packbench.datasets.prepare import prepare_dataset
from packbench.datasets.store import load_dataset
from packbench.registry import RegistryError


def test_get_recipe__unknown_lists_known():
    with pytest.raises(RegistryError, match="blockout-v1"):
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
