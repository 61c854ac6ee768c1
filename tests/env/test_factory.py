from packbench.env.core import PackingCore
from packbench.env.factory import env_config_for, make_core


def test_make_core__builds_one_core_from_a_dataset_or_its_folder(blockout_dataset):
    over = {"sim": {"mode": "kinematic"}, "buffer_size": 2}
    for given in (blockout_dataset, str(blockout_dataset.root)):
        core = make_core(given, over)
        try:
            assert isinstance(core, PackingCore) and core.cfg == env_config_for(blockout_dataset, over)
            assert core.dataset.content_hash == blockout_dataset.content_hash
        finally:
            core.close()


def _categorised_dataset(tmp_path, sequences):
    """A tiny all-categories dataset (ABC-like): 3 objects x 3 poses, pose 2 the most stable."""
    import numpy as np

    from packbench.datasets.store import PreparedDataset
    from packbench.types import PreparedObject, StablePose

    poses = tuple(StablePose(np.eye(4), p) for p in (0.2, 0.3, 0.5))
    objs = tuple(PreparedObject(n, 1e-3, (0.1, 0.1, 0.1), poses, f"m/{n}", f"p/{n}", f"q/{n}", 1, "part")
                 for n in ("a", "b", "c"))
    manifest = {"name": "tiny", "container_m": [0.3, 0.3, 0.3]}
    if sequences is not None:
        manifest["sequences"] = sequences
    return PreparedDataset(tmp_path, manifest, objs)


def _poses_drawn(ds, name=None):
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.factory import make_generator

    gen, gen_id = make_generator(ds, name)
    return gen_id, {it.pose for s in generate_sequences(gen, 20, seed=0) for it in s.items}


def test_make_generator__all_category_dataset_with_uniform_recipe_draws_every_pose(tmp_path):
    assert _poses_drawn(_categorised_dataset(tmp_path, {"generator": "uniform"})) == ("uniform-v0", {0, 1, 2})


def test_make_generator__category_recipe_draws_the_most_stable_pose_only(tmp_path):
    assert _poses_drawn(_categorised_dataset(tmp_path, {"generator": "category"})) == ("category-v0", {2})


def test_make_generator__legacy_manifest_without_the_field_keeps_the_old_rule(tmp_path):
    assert _poses_drawn(_categorised_dataset(tmp_path, None)) == ("category-v0", {2})


def test_make_generator__explicit_name_overrides_the_dataset(tmp_path):
    assert _poses_drawn(_categorised_dataset(tmp_path, {"generator": "category"}), "uniform")[1] == {0, 1, 2}


def test_make_generator__unknown_recorded_generator_is_refused(tmp_path):
    import pytest

    from packbench.datasets.store import DatasetError

    with pytest.raises(DatasetError, match="sequences.generator: 'zigzag'"):
        _poses_drawn(_categorised_dataset(tmp_path, {"generator": "zigzag"}))


def test_recipes__only_kitchen_uses_the_category_emitter():
    from packbench.build.catalog import get_recipe

    assert {n: get_recipe(n).sequence_generator for n in ("blockout", "general", "kitchen", "abc")} == {
        "blockout": "uniform", "general": "uniform", "kitchen": "category", "abc": "uniform"}


def test_prepare__records_the_generator_and_keeps_the_uniform_hash(blockout_dataset):
    from packbench.datasets.store import manifest_content_hash

    m = blockout_dataset.manifest
    assert m["sequences"] == {"generator": "uniform"} and blockout_dataset.sequence_generator == "uniform"
    legacy = {k: v for k, v in m.items() if k != "sequences"}
    assert manifest_content_hash(legacy) == manifest_content_hash(m) == blockout_dataset.content_hash
    assert manifest_content_hash({**m, "sequences": {"generator": "category"}}) != m["content_hash"]
