"""Loading a prepared dataset: the recorded content hash and file digests are checked."""

import json

import pytest

from packbench.datasets.store import DatasetError, load_dataset


def _edit_manifest(root, edit):
    m = json.loads((root / "manifest.json").read_text())
    edit(m)
    (root / "manifest.json").write_text(json.dumps(m, indent=2))


def test_load_dataset__records_digests_and_a_content_hash_that_reloads_equal(copy):
    ds = load_dataset(copy)
    assert len(ds.content_hash) == 16 and ds.content_hash == ds.manifest["content_hash"]
    for o in ds.manifest["objects"]:
        assert set(o["files_sha256"]) == {"mesh", "parts", "points"}
    assert load_dataset(copy).content_hash == ds.content_hash


@pytest.mark.parametrize("edit", [
    lambda m: m["objects"][2].update(volume_m3=m["objects"][2]["volume_m3"] * 10),
    lambda m: m["objects"][0]["poses"][0]["transform"][0].__setitem__(3, 0.01),
    lambda m: m["objects"][1]["poses"][0].update(probability=0.5),
    lambda m: m["objects"][3].update(category="fruit"),
    lambda m: m["objects"][4]["files_sha256"].update(parts="0" * 64),
    lambda m: m["env_hints"].update(dtheta=0.1),
    lambda m: m.update(container_m=[0.5, 0.5, 0.5]),
], ids=["volume x10", "pose translation", "probability", "category", "digest", "dtheta", "container"])
def test_load_dataset__refuses_an_edited_manifest_naming_it(copy, edit):
    _edit_manifest(copy, edit)
    with pytest.raises(DatasetError, match=r"manifest\.json: its entries no longer match the content hash"):
        load_dataset(copy)


@pytest.mark.parametrize("role, rel", [("parts", "parts/l4.obj"), ("mesh", "meshes/t4.obj"),
                                       ("points", "points/z4.npz")])
def test_load_dataset__refuses_a_truncated_object_file_naming_it(copy, role, rel):
    path = copy / rel
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DatasetError, match=rf"{rel}: its SHA-256 differs .* \(the {role} file of object"):
        load_dataset(copy)
    path.unlink()
    with pytest.raises(DatasetError, match=rf"{rel}: missing"):
        load_dataset(copy)


def test_load_dataset__refuses_a_manifest_from_before_digests_and_says_to_rerun_prepare(copy):
    _edit_manifest(copy, lambda m: (m.pop("content_hash"), [o.pop("files_sha256") for o in m["objects"]]))
    with pytest.raises(DatasetError, match=r"manifest\.json: records no file digests.*re-run `packbench prepare "
                                           r"blockout --out .*blockout-v2`"):
        load_dataset(copy)


def test_load_dataset__missing_hint_suggests_prepare_only_for_a_recipe():
    with pytest.raises(DatasetError, match=r"prepare it first: packbench prepare kitchen$"):
        load_dataset("kitchen")
    with pytest.raises(DatasetError, match=r"'kitchn' is neither a dataset folder nor a dataset recipe.*"
                                           r"packbench datasets list") as exc:
        load_dataset("kitchn")
    assert "packbench prepare" not in str(exc.value)


def test_load_dataset__a_recipe_name_never_resolves_to_an_earlier_recipe_version(copy, tmp_path):
    # blockout is version 2 (0.059 m cells, 23 poses): a v1 build left under the data root has
    # other data and must not stand in for it; asked for by its id, it is loaded
    import os
    import shutil
    from pathlib import Path

    old = Path(os.environ["PACKBENCH_HOME"]) / "datasets" / "blockout-v1"
    shutil.copytree(copy, old)
    with pytest.raises(DatasetError, match=r"blockout-v2/manifest\.json: no dataset manifest; prepare it first: "
                                           r"packbench prepare blockout \(blockout-v1 under the data root was "
                                           r"built by an earlier version of this recipe and is not used\)"):
        load_dataset("blockout")
    assert load_dataset("blockout-v1").root == old
