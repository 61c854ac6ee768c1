import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from packbench.build.prepare import PrepareError, prepare_dataset
from packbench.config import PrepareConfig, with_overrides
from packbench.datasets.store import SCHEMA_VERSION, DatasetError, load_dataset
from packbench.types import Shape

#: Hand counts of kept poses per BlockOut piece (derivations in tests/poses/test_dedup.py).
BLOCKOUT_KEPT = {"monocube": 1, "domino": 2, "i3": 2, "square": 2, "v3": 3, "l4": 5, "t4": 4, "z4": 4}


def _box(name, extents=(0.04, 0.05, 0.06)):
    m = trimesh.creation.box(extents)
    return Shape(name, np.asarray(m.vertices), np.asarray(m.faces), {"kind": "test"}, "CC0-1.0")


def _strip(manifest):
    m = dict(manifest)
    m.pop("created")
    return m


def test_blockout_dataset__kept_poses_match_hand_counts(blockout_dataset):
    kept = {o.name: len(o.poses) for o in blockout_dataset.objects}
    assert kept == BLOCKOUT_KEPT
    for o in blockout_dataset.objects:
        assert sum(p.probability for p in o.poses) == pytest.approx(1.0, abs=1e-6)
        # every pose is simulator-stable, except the admitted knife edge (Z4 on its end)
        assert all(p.evidence is not None and (p.evidence.stable or p.knife_edge) for p in o.poses)
        v, _ = blockout_dataset.load_mesh(o.name)
        # the most probable pose of every piece is lying flat: one cube (0.059 m) high
        w0 = v @ o.poses[0].transform[:3, :3].T + o.poses[0].transform[:3, 3]
        assert w0[:, 2].max() == pytest.approx(0.059, abs=1e-6)
        for p in o.poses:  # canonical frame: resting on z=0, FLB corner at the origin, s_x <= s_y
            w = v @ p.transform[:3, :3].T + p.transform[:3, 3]
            assert np.allclose(w.min(axis=0), 0.0, atol=1e-6)
            ext = w.max(axis=0)
            assert ext[0] <= ext[1] + 1e-6
    vol = {o.name: o.volume for o in blockout_dataset.objects}
    assert vol["t4"] == pytest.approx(4 * 0.059**3, rel=1e-9)


def test_blockout_dataset__hulls_are_the_cubes(blockout_dataset):
    cells = {"monocube": 1, "domino": 2, "i3": 3, "square": 4, "v3": 3, "l4": 4, "t4": 4, "z4": 4}
    assert {o.name: o.n_hulls for o in blockout_dataset.objects} == cells


def test_prepare__format_round_trip_and_checks(tmp_path):
    out = tmp_path / "ds"
    rep = prepare_dataset([_box("a"), _box("b", (0.03, 0.03, 0.03))], out, name="toy", workers=0, progress=False)
    ds = load_dataset(out)
    assert rep.n_shapes == 2 and ds.summary()["n_shapes"] == 2
    m = json.loads((out / "manifest.json").read_text())
    assert m["schema_version"] == SCHEMA_VERSION and m["units"] == "metres" and m["container_m"] == [0.32, 0.32, 0.3]
    assert len(ds.object("a").poses) == 3 and len(ds.object("b").poses) == 1
    assert ds.load_points("a").shape == (4096, 3) and ds.load_points("a").dtype == np.float32
    assert np.allclose(np.ptp(ds.load_mesh("a")[0], axis=0), (0.04, 0.05, 0.06))
    m["schema_version"] = 99
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="schema version 99"):
        load_dataset(out)
    (out / "manifest.json").write_text("{oops")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(out)


def test_prepare__bad_inputs_are_rejected_and_batch_continues(tmp_path):
    nan = _box("nan")
    v = nan.vertices.copy()
    v[0, 0] = np.nan
    sheet_v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0]], float)
    shapes = [
        _box("good"),
        Shape("nan", v, nan.faces),
        Shape("sheet", sheet_v, np.array([[0, 1, 2], [1, 3, 2]])),
        Shape("empty", np.zeros((0, 3)), np.zeros((0, 3), int)),
        type("Rejected", (), {"name": "broken.stl", "source": {"path": "broken.stl"}, "reason": "unreadable file"})(),
    ]
    lines = []
    rep = prepare_dataset(shapes, tmp_path / "ds", workers=0, progress=False, log=lines.append)
    assert rep.n_shapes == 1
    reasons = {r["name"]: r["reason"] for r in rep.rejected}
    assert set(reasons) == {"nan", "sheet", "empty", "broken.stl"}
    assert "NaN" in reasons["nan"] and "empty" in reasons["empty"] and "unreadable" in reasons["broken.stl"]
    assert reasons["sheet"]  # a zero-volume sheet has a specific reason too
    assert len(load_dataset(tmp_path / "ds").manifest["rejected"]) == 4 and len(lines) == 3
    with pytest.raises(PrepareError, match="strict"):
        prepare_dataset(shapes, tmp_path / "ds2", workers=0, progress=False, strict=True, log=lines.append)
    with pytest.raises(PrepareError, match="nothing could be prepared"):
        prepare_dataset(shapes[1:], tmp_path / "ds3", workers=0, progress=False, log=lines.append)


def test_prepare__rerun_reuses_records_and_tolerance_change_recomputes_only_its_stage(tmp_path, monkeypatch):
    shapes = [_box("a"), _box("b", (0.02, 0.05, 0.08))]
    out = tmp_path / "ds"
    prepare_dataset(shapes, out, workers=0, progress=False)
    first = json.loads((out / "manifest.json").read_text())
    rep = prepare_dataset(shapes, out, workers=0, progress=False)
    assert rep.n_reused == 2
    assert _strip(json.loads((out / "manifest.json").read_text())) == _strip(first)

    import packbench.poses.stable as stable

    calls = []
    real = stable.compute_stable_poses
    monkeypatch.setattr(stable, "compute_stable_poses", lambda *a, **k: calls.append(1) or real(*a, **k))
    cfg = with_overrides(PrepareConfig(), {"dedup": {"c": 0.2}})
    rep = prepare_dataset(shapes, out, cfg, workers=0, progress=False)
    assert rep.n_reused == 0 and calls == []  # dedup changed; stable poses came from the stage cache


@pytest.mark.slow
def test_prepare__killed_run_resumes_to_the_same_manifest(tmp_path):
    env = {**os.environ, "PACKBENCH_HOME": str(tmp_path / "home")}
    ref = tmp_path / "ref"
    cmd = [sys.executable, "-m", "packbench.cli", "prepare", "blockout",
           "--no-progress", "--workers", "1", "--no-cache"]
    subprocess.run(cmd + ["--out", str(ref)], env=env, check=True, capture_output=True)
    out = tmp_path / "killed"
    proc = subprocess.Popen(cmd + ["--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / ".work" / "objects").glob("*.json"))) < 3:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists()
    subprocess.run(cmd[:-1] + ["--out", str(out)], env=env, check=True, capture_output=True)
    a = _strip(json.loads((ref / "manifest.json").read_text()))
    b = _strip(json.loads((out / "manifest.json").read_text()))
    assert a == b


@pytest.mark.slow
def test_prepare__mixed_broken_folder_end_to_end(tmp_path):
    """Good meshes are prepared; broken ones are repaired (with QA numbers) or rejected with a
    reason; nothing crashes; the CLI exits 0 because something was prepared."""
    from click.testing import CliRunner

    from packbench.cli import main

    from fixtures_broken import write_broken_folder

    expected = write_broken_folder(tmp_path / "in", with_scan=False)
    out = tmp_path / "ds"
    r = CliRunner().invoke(main, ["prepare", "general", "--source", str(tmp_path / "in"), "--out", str(out),
                                  "--workers", "1", "--no-progress", "--timeout", "300",
                                  "--set", "decompose.preset=fast", "--set", "decompose.max_hulls=8"])
    assert r.exit_code == 0, r.output
    ds = load_dataset(out)
    prepared = {o.name for o in ds.objects}
    rejected = {x["name"]: x["reason"] for x in ds.manifest["rejected"]}
    assert prepared | set(rejected) == set(expected)
    for name, (stage, _) in expected.items():
        if name.startswith("good__"):
            assert name in prepared, rejected.get(name)
    for o in ds.objects:
        assert {"watertight_method", "surface_dist_mean_rel", "volume_after"} <= set(o.qa)
    assert all(reason for reason in rejected.values())
    assert "rejected" in r.output


def _blockout_into(out, **kw):
    from packbench.build.catalog import get_recipe

    recipe = get_recipe("blockout")
    shapes, sources = recipe.shapes([], None, 0)
    return prepare_dataset(shapes, out, recipe.prepare_config(), name=recipe.name, sources=sources,
                           env_hints=recipe.env_hints, workers=0, progress=False, **kw)


def test_prepare__rerun_on_a_build_from_before_digests_only_rewrites_the_manifest(blockout_dataset, tmp_path,
                                                                                  monkeypatch):
    import shutil

    import packbench.build.prepare as prep

    out = tmp_path / "blockout-v2"
    shutil.copytree(blockout_dataset.root, out)
    files = {p: p.read_bytes() for d in ("meshes", "parts", "points") for p in (out / d).iterdir()}
    for rec in (out / ".work" / "objects").glob("*.json"):  # as an older packbench left them
        r = json.loads(rec.read_text())
        r["entry"].pop("files_sha256")
        rec.write_text(json.dumps(r))
    m = json.loads((out / "manifest.json").read_text())
    m.pop("content_hash")
    for o in m["objects"]:
        o.pop("files_sha256")
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="records no file digests"):
        load_dataset(out)
    monkeypatch.setattr(prep, "prepare_object", lambda *a, **k: pytest.fail("an object was recomputed"))
    rep = _blockout_into(out)
    assert rep.n_reused == 8 and rep.stage_seconds == {}
    assert load_dataset(out).content_hash == blockout_dataset.content_hash
    assert {p: p.read_bytes() for p in files} == files
    assert all("files_sha256" in json.loads(r.read_text())["entry"] for r in (out / ".work" / "objects").glob("*.json"))


def test_prepare__rerun_rebuilds_an_object_whose_file_was_truncated(blockout_dataset, tmp_path):
    import shutil

    out = tmp_path / "blockout-v2"
    shutil.copytree(blockout_dataset.root, out)
    parts = out / "parts" / "l4.obj"
    good = parts.read_bytes()
    parts.write_bytes(good[: len(good) // 2])
    with pytest.raises(DatasetError, match=r"parts/l4\.obj: its SHA-256 differs"):
        load_dataset(out)
    rep = _blockout_into(out)
    assert rep.n_reused == 7 and parts.read_bytes() == good
    assert load_dataset(out).content_hash == blockout_dataset.content_hash


def test_prepare__qa_decomposition_is_the_same_whether_coacd_ran_or_its_cache_answered(tmp_path):
    import manifold3d as m3d

    mesh = (m3d.Manifold.cube([0.12, 0.04, 0.04]) + m3d.Manifold.cube([0.04, 0.12, 0.04])).to_mesh()
    ell = Shape("ell", np.asarray(mesh.vert_properties, np.float64)[:, :3], np.asarray(mesh.tri_verts, np.int64),
                {"kind": "test"}, "CC0-1.0")
    cfg = with_overrides(PrepareConfig(), {"decompose": {"preset": "fast", "max_hulls": 4}})
    prepare_dataset([ell], tmp_path / "a", cfg, name="toy", workers=0, progress=False)  # CoACD runs
    prepare_dataset([ell], tmp_path / "b", cfg, name="toy", workers=0, progress=False)  # its cache answers
    a, b = (_strip(json.loads((tmp_path / d / "manifest.json").read_text())) for d in "ab")
    assert a["objects"][0]["qa"]["decomposition"] == "coacd"
    assert a == b


def test_prepare__object_below_the_minimum_size_is_rejected_with_that_reason(tmp_path):
    from packbench.build.catalog import scale_source

    mixed = [_box("big_mm", (40.0, 32.0, 24.0)), _box("small_m", (0.05, 0.04, 0.03))]
    cfg = with_overrides(PrepareConfig(), {"scale": {"mode": "folder"}})
    lines = []
    shapes, _ = scale_source(mixed, cfg, 0, "X", log=lines.append)
    assert "spread" in lines[0] and "scale.mode=folder" in lines[0]
    rep = prepare_dataset(shapes, tmp_path / "ds", cfg, workers=0, progress=False, log=lines.append)
    assert rep.n_shapes == 1
    (r,) = rep.rejected
    assert r["name"] == "small_m" and "below the minimum size: largest extent" in r["reason"]
    assert "< scale.min_extent_m = 10 mm" in r["reason"]


def test_prepare__rejections_are_cached_like_successes_and_no_cache_recomputes(tmp_path, monkeypatch):
    import packbench.build.prepare as prep

    calls = []
    real = prep.prepare_object
    monkeypatch.setattr(prep, "prepare_object", lambda shape, *a: calls.append(shape.name) or real(shape, *a))
    speck = _box("speck", (0.004, 0.003, 0.002))  # below scale.min_extent_m
    shapes, out = [_box("good"), speck], tmp_path / "ds"
    first = prepare_dataset(shapes, out, workers=0, progress=False, log=lambda m: None)
    assert sorted(calls) == ["good", "speck"] and [r["name"] for r in first.rejected] == ["speck"]
    calls.clear()
    again = prepare_dataset(shapes, out, workers=0, progress=False, log=lambda m: None)
    assert calls == [] and again.n_reused == 1 and again.n_reused_rejected == 1  # no work at all
    assert again.rejected == first.rejected
    assert json.loads((out / "manifest.json").read_text())["rejected"] == first.rejected
    prepare_dataset(shapes, out, workers=0, progress=False, use_cache=False, log=lambda m: None)
    assert sorted(calls) == ["good", "speck"]


def test_prepare__timeout_rejection_is_retried_only_under_a_longer_limit():
    from packbench.build.prepare import _reusable_rejection

    rec = {"key": "k", "kind": "timeout", "timeout_s": 60.0, "record": {"reason": "time limit of 60 s exceeded"}}
    assert _reusable_rejection(rec, "k", workers=1, timeout_s=60.0)
    assert not _reusable_rejection(rec, "k", workers=1, timeout_s=600.0)
    assert not _reusable_rejection(rec, "k", workers=0, timeout_s=60.0)  # in-process: no limit at all
    assert not _reusable_rejection(rec, "other", workers=1, timeout_s=60.0)
    assert _reusable_rejection({**rec, "kind": "error"}, "k", workers=0, timeout_s=600.0)


def test_prepare__second_prepare_into_the_same_folder_is_refused(tmp_path):
    from click.testing import CliRunner

    from packbench.cli import main

    out = tmp_path / "ds"
    (out / ".work").mkdir(parents=True)
    holder = subprocess.Popen(  # another prepare, as far as the lock can tell
        [sys.executable, "-c", "import sys, time; from filelock import FileLock; lock = FileLock(sys.argv[1]); "
         "lock.acquire(); print('held', flush=True); time.sleep(60)", str(out / ".work" / "prepare.lock")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(PrepareError, match="another prepare is writing this dataset folder"):
            prepare_dataset([_box("a")], out, workers=0, progress=False)
        r = CliRunner().invoke(main, ["prepare", "blockout", "--out", str(out), "--workers", "0", "--no-progress"])
        assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1
        assert r.output.startswith(f"error: {out}: another prepare is writing this dataset folder")
    finally:
        holder.kill()
        holder.wait()
    rep = prepare_dataset([_box("a")], out, workers=0, progress=False)  # a killed holder leaves no lock behind
    assert rep.n_shapes == 1


def test_prepare__mixed_third_party_folder_keeps_every_valid_mesh_and_rejects_every_broken_one(tmp_path, monkeypatch):
    """The done-when of issue 18: valid meshes in mm / cm / m as OBJ, STL, PLY, OFF (comments,
    polygon faces), URDF and a non-UTF-8 name; broken ones (truncated, NaN, empty, not a mesh, a bad
    index, a URDF path leaving the folder, a dangling link, an unreadable file) each rejected with
    its reason; the batch goes on and a re-run does no work."""
    import builtins

    from click.testing import CliRunner

    from packbench.cli import main

    from fixtures_mixed import write_mixed_folder

    src = tmp_path / "in"
    expected = write_mixed_folder(src)
    trimesh.creation.box((0.05, 0.05, 0.05)).export(src / "broken" / "locked.obj")
    expected["broken__locked"] = ("rejected", "cannot read")
    real_open = builtins.open

    def fake_open(file, *args, **kwargs):  # what mode 000 gives a non-root user (the tests run as root)
        if str(file).endswith("locked.obj"):
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    out = tmp_path / "ds"
    cmd = ["prepare", "general", "--source", str(src), "--out", str(out), "--workers", "0", "--no-progress"]
    r = CliRunner().invoke(main, cmd)
    assert r.exit_code == 0, r.output
    assert "sizes spread" in r.output and "per_object" in r.output  # the mixed units are named
    raw = (out / "manifest.json").read_bytes().decode("utf-8")  # valid UTF-8 JSON, no escaped surrogates
    assert "\\udc" not in raw
    ds = load_dataset(out)
    kept = {o.name: o for o in ds.objects}
    rejected = {x["name"]: x["reason"] for x in ds.manifest["rejected"]}
    assert set(kept) == {n for n, (o, _) in expected.items() if o == "kept"}, rejected
    for name, (outcome, detail) in expected.items():
        if outcome == "rejected":
            assert detail in rejected[name], (name, rejected[name])
    for o in kept.values():  # each object sized for the bin, its factor recorded
        assert 0.04 < max(o.extents) < 0.9 * 0.30 and o.source.get("path")
    entries = {e["name"]: e for e in ds.manifest["objects"]}
    assert entries["mm__box"]["scale"] < 0.01 and entries["m__cube"]["scale"] > 0.5
    assert entries["robot__gadget"]["source"]["parts"] == "collision"
    assert entries["cm__caf"]["source"]["path"].endswith("caf\\xe9.obj")
    assert ds.manifest["sources"][0]["scale_mode"] == "per_object"
    again = CliRunner().invoke(main, cmd + ["--json"])
    assert json.loads(again.stdout)["n_reused"] == len(kept)
