"""The deep check of a prepared build (``packbench datasets verify``)."""

import json

import numpy as np

from packbench.datasets.store import load_dataset, manifest_content_hash
from packbench.datasets.verify import verify_dataset


def _rewrite(root, edit):
    """Edit the manifest as a buggy writer would: entries and their content hash agree."""
    m = json.loads((root / "manifest.json").read_text())
    edit(m)
    m["content_hash"] = manifest_content_hash(m)
    (root / "manifest.json").write_text(json.dumps(m))


def test_verify_dataset__a_fresh_build_is_clean(blockout_dataset):
    root, problems, n = verify_dataset(blockout_dataset.root)
    assert problems == [] and n == 8 and root == blockout_dataset.root


def test_verify_dataset__finds_what_digests_cannot_see_one_line_per_problem(copy):
    def edit(m):
        by = {o["name"]: o for o in m["objects"]}
        by["i3"]["volume_m3"] *= 10
        by["t4"]["volume_m3"] = -1.0
        row = by["l4"]["poses"][0]["transform"][0]
        row[:3] = [1.5 * x for x in row[:3]]  # a stretch, not a rotation
        by["domino"]["poses"][1]["probability"] = 0.9
        by["z4"]["n_hulls"] = 3
    _rewrite(copy, edit)
    load_dataset(copy)  # consistent hashes: loading alone cannot tell
    _, problems, _ = verify_dataset(copy)
    mpath = f"{copy}/manifest.json"
    expect = [f"{copy}/meshes/i3.obj: the mesh encloses 0.000616137 m^3 "
              f"but the manifest's volume_m3 of 'i3' is 0.00616137",
              f"{mpath}: object 't4': volume_m3 -1.0 is not a positive number",
              f"{mpath}: object 'l4' pose 0: transform is not a rigid motion",
              f"{mpath}: object 'domino': kept pose probabilities sum to",
              f"{copy}/parts/z4.obj: holds 4 parts but the manifest's n_hulls of 'z4' is 3"]
    for start in expect:
        assert sum(p.startswith(start) for p in problems) == 1, (start, problems)
    assert len(problems) == len(expect)


def test_verify_dataset__reports_changed_and_unparsable_files(copy):
    parts = copy / "parts" / "l4.obj"
    parts.write_text(parts.read_text()[: parts.stat().st_size // 2])
    (copy / "points" / "v3.npz").write_bytes(b"garbage")
    with np.load(copy / "points" / "square.npz") as z:
        pts, normals = z["points"].copy(), z["normals"]
    pts[7, 1] = np.nan
    np.savez_compressed(copy / "points" / "square.npz", points=pts, normals=normals)
    _, problems, _ = verify_dataset(copy)
    by_file = {}
    for p in problems:
        path, _, what = p.partition(": ")
        by_file.setdefault(path[len(str(copy)) + 1:], []).append(what)
    changed = "its SHA-256 differs from the one manifest.json recorded (changed after prepare)"
    assert set(by_file) == {"parts/l4.obj", "points/v3.npz", "points/square.npz"}
    assert by_file["parts/l4.obj"][0] == changed and by_file["parts/l4.obj"][1].startswith("does not parse as OBJ")
    assert by_file["points/v3.npz"][0] == changed and by_file["points/v3.npz"][1].startswith("does not load as NPZ")
    assert by_file["points/square.npz"] == [changed, "non-finite points or normals"]


def test_verify_dataset__a_missing_manifest_is_one_problem(tmp_path):
    root, problems, n = verify_dataset(tmp_path)
    assert n == 0 and problems == [f"{tmp_path}/manifest.json: no dataset manifest"]
