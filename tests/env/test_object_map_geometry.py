"""The object heightmaps come from the collision parts the simulator uses (``env.object_maps``)."""

import numpy as np
import pytest

from packbench.config import ConfigError, EnvConfig, with_overrides
from packbench.datasets.sequences import Item
from packbench.env.core import PackingCore
from packbench.env.factory import env_config_for


@pytest.fixture(scope="module")
def cup(tmp_path_factory):
    """A 6 x 6 x 4 cm cup with a 4 x 4 x 3 cm cavity open at the top, whose source ships one
    convex part: its hull, the full box (as a coarse decomposition fills a bowl or a bore)."""
    import manifold3d
    import trimesh

    from packbench.build.prepare import prepare_dataset
    from packbench.config import PrepareConfig
    from packbench.datasets.store import load_dataset
    from packbench.types import Shape

    outer = manifold3d.Manifold.cube([0.06, 0.06, 0.04])
    cavity = manifold3d.Manifold.cube([0.04, 0.04, 0.04]).translate([0.01, 0.01, 0.01])
    m = (outer - cavity).to_mesh()
    mesh = trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts))
    assert mesh.is_watertight
    hull = trimesh.creation.box([0.06, 0.06, 0.04]).apply_translation([0.03, 0.03, 0.02])
    shape = Shape("cup", np.asarray(mesh.vertices), np.asarray(mesh.faces), {"kind": "test"}, "CC0-1.0",
                  parts=((np.asarray(hull.vertices), np.asarray(hull.faces)),))
    out = tmp_path_factory.mktemp("cup") / "ds"
    prepare_dataset([shape], out, PrepareConfig(), name="cup", workers=0, progress=False)
    return load_dataset(out)


def _maps(ds, geometry):
    core = PackingCore(ds, EnvConfig(container=ds.container, object_maps=geometry))
    return [core.object_maps(Item("cup", p)) for p in range(len(ds.object("cup").poses))]


def test_object_maps__default_is_the_collision_parts_which_fill_the_cavity(cup):
    assert EnvConfig().object_maps == "parts"
    assert cup.object("cup").n_hulls == 1
    parts, mesh = _maps(cup, "parts"), _maps(cup, "mesh")
    cavity_seen = 0
    for per_rot_p, per_rot_m in zip(parts, mesh):
        for p, m in zip(per_rot_p, per_rot_m):
            cells = np.isfinite(p.bottom)  # the footprint (a diamond at 45°)
            assert np.array_equal(cells, np.isfinite(m.bottom))
            # the part is the full box: flat bottom and top over the whole footprint
            np.testing.assert_allclose(p.bottom[cells], 0.0, atol=1e-6)
            np.testing.assert_allclose(p.top[cells], p.height, atol=1e-6)
            # the mesh's maps show the cavity (open up: a low top; open down: a high bottom)
            gap = max(float(np.max(p.top[cells] - m.top[cells])), float(np.max(m.bottom[cells] - p.bottom[cells])))
            cavity_seen += gap > 0.025
    assert cavity_seen > 0


def test_object_maps__cached_on_disk_per_geometry(cup):
    a = PackingCore(cup, EnvConfig(container=cup.container))
    b = PackingCore(cup, EnvConfig(container=cup.container, object_maps="mesh"))
    assert a._map_path(Item("cup", 0)) != b._map_path(Item("cup", 0))


def test_object_maps__blockout_parts_and_mesh_give_identical_maps(blockout_dataset):
    cfg = env_config_for(blockout_dataset)
    parts = PackingCore(blockout_dataset, cfg)
    mesh = PackingCore(blockout_dataset, with_overrides(cfg, {"object_maps": "mesh"}))
    for obj in blockout_dataset.objects:
        for k in range(len(obj.poses)):
            for p, m in zip(parts.object_maps(Item(obj.name, k)), mesh.object_maps(Item(obj.name, k))):
                assert np.array_equal(p.bottom, m.bottom) and np.array_equal(p.top, m.top)
                np.testing.assert_array_equal(p.transform, m.transform)


def test_object_maps__unknown_geometry_refused():
    with pytest.raises(ConfigError, match="object_maps"):
        with_overrides(EnvConfig(), {"object_maps": "hull"})


def test_object_maps__the_disk_cache_gives_them_back_bit_for_bit(cup):
    from packbench.env.core import _load_maps

    cfg = EnvConfig(container=cup.container)
    item = Item("cup", 0)
    fresh = PackingCore(cup, cfg).maps.precompute("cup", 0, PackingCore(cup, cfg).thetas)
    core = PackingCore(cup, cfg)
    core.object_maps(item)  # written on first use, or read if an earlier test wrote it
    path = core._map_path(item)
    assert path.exists()
    loaded = _load_maps(path, cfg.dh)
    assert len(loaded) == len(fresh) == len(core.thetas)
    for a, b in zip(fresh, loaded):
        for f in ("bottom", "top", "offset", "transform", "size"):
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype and np.array_equal(x, y), f
        assert (a.height, a.theta, a.dh) == (b.height, b.theta, b.dh)
    # a file whose arrays disagree is not trusted: the maps are computed again and rewritten
    with np.load(path) as z:
        arrays = dict(z)
    np.savez_compressed(path, **{**arrays, "top": arrays["top"][:-1]})
    with pytest.raises(ValueError, match="do not agree"):
        _load_maps(path, cfg.dh)
    again = PackingCore(cup, cfg).object_maps(item)
    assert all(np.array_equal(a.top, b.top) for a, b in zip(fresh, again))
    assert len(_load_maps(path, cfg.dh)) == len(fresh)
