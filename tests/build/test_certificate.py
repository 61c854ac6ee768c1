import json
from dataclasses import replace

import manifold3d as m3d
import numpy as np
import pytest

from packbench.build.certificate import (
    CERTIFICATES_FILE,
    CertificateError,
    build_instances,
    load_certificates,
    replay_certificate,
)


def _placed(ds, piece):
    v, f = ds.load_mesh(piece["object"])
    T = np.asarray(piece["transform"])
    return v @ T[:3, :3].T + T[:3, 3], f


def test_build_instances__every_solid_survives_and_its_sequence_is_its_pieces_shuffled(cut_dataset):
    ds, cfg, report = cut_dataset
    assert (report.n_cut, report.n_emitted, report.dropped) == (2, 2, [])
    seqs, _, certs = load_certificates(ds)
    for s in seqs:
        cert = certs[s.sequence_id]
        assert sorted(it.object for it in s.items) == sorted(p["object"] for p in cert["pieces"])
        assert [it.object for it in s.items] != sorted(it.object for it in s.items) or len(s.items) < 3
        assert all(0 <= it.pose < len(ds.object(it.object).poses) for it in s.items)
        # u* is the pieces' volume over the bin's, a little below the fill (the gaps)
        assert cert["u_star"] == pytest.approx(sum(ds.object(p["object"]).volume for p in cert["pieces"])
                                               / ds.container.volume)
        g, c = cfg.cut.gap_m, ds.container
        assert cert["solid_volume_m3"] == pytest.approx((c.sx - 2 * g) * (c.sy - 2 * g) * 0.5 * c.sz, rel=1e-9)
        assert 0.45 < cert["u_star"] < 0.5


def test_certificate__pieces_lie_inside_the_bin_and_do_not_overlap(cut_dataset):
    ds, _, _ = cut_dataset
    size = np.array(ds.container.size)
    for cert in load_certificates(ds)[2].values():
        solids = []
        for piece in cert["pieces"]:
            v, f = _placed(ds, piece)
            assert v.min() >= -1e-9 and np.all(v.max(axis=0) <= size + 1e-9)
            solids.append(m3d.Manifold(m3d.Mesh(vert_properties=v.astype(np.float32),
                                                tri_verts=f.astype(np.uint32))))
        overlap = sum((a ^ b).volume() for i, a in enumerate(solids) for b in solids[i + 1:])
        assert overlap <= 1e-9 * ds.container.volume


def test_replay_certificate__packs_every_piece_so_the_oracle_reaches_gap_zero(cut_dataset):
    import pandas as pd

    from packbench.bench.metrics import with_optimality_gaps
    from packbench.env.factory import env_config_for

    ds, cfg, _ = cut_dataset
    env = env_config_for(ds)
    for sid, cert in load_certificates(ds)[2].items():
        rep = replay_certificate(ds, cert["pieces"], env.sim, env.bounds_tol_m, cfg.cut.replay_drift_m,
                                 cfg.cut.replay_rotation_rad)
        assert rep.ok and rep.n_out == 0 and rep.max_drift_m < 2e-3
        # the certificate "method": every piece where the certificate puts it
        df = pd.DataFrame({"sequence_id": [sid], "utility": [rep.utility]})
        gap = with_optimality_gaps(df, {sid: cert["u_star"]})["opt_gap"].iloc[0]
        assert abs(gap) < 1e-9


def test_replay_certificate__a_displaced_piece_is_caught(cut_dataset):
    from packbench.env.factory import env_config_for

    ds, cfg, _ = cut_dataset
    env = env_config_for(ds)
    pieces = [dict(p) for p in load_certificates(ds)[2][0]["pieces"]]
    T = np.asarray(pieces[0]["transform"]).copy()
    T[0, 3] += 0.5  # half a metre off: outside the bin
    pieces[0]["transform"] = T.tolist()
    rep = replay_certificate(ds, pieces, env.sim, env.bounds_tol_m, cfg.cut.replay_drift_m, cfg.cut.replay_rotation_rad)
    assert not rep.ok and rep.n_out >= 1 and "outside the bin" in rep.reason


def test_build_instances__drops_instances_whose_certificate_does_not_survive(cut_dataset, tmp_path):
    import shutil

    ds, cfg, _ = cut_dataset
    root = tmp_path / "copy"
    shutil.copytree(ds.root, root)
    (root / CERTIFICATES_FILE).unlink()
    strict = replace(cfg, cut=replace(cfg.cut, replay_drift_m=0.0))  # any settling at all fails
    with pytest.raises(CertificateError, match=r"no instance survived \(2 dropped: certificate did not survive"):
        build_instances(root, strict)
    assert not (root / CERTIFICATES_FILE).exists()


def test_load_certificates__refuses_a_file_from_another_build(cut_dataset, tmp_path):
    import shutil

    from packbench.datasets.store import load_dataset

    ds, _, _ = cut_dataset
    root = tmp_path / "copy"
    shutil.copytree(ds.root, root)
    path = root / CERTIFICATES_FILE
    data = json.loads(path.read_text())
    data["dataset_content_hash"] = "0" * 64
    path.write_text(json.dumps(data))
    with pytest.raises(CertificateError, match="certificates.json: made from a build of content hash 0000"):
        load_certificates(load_dataset(root))


@pytest.mark.slow
def test_build_instances__jigsaw_pieces_keep_their_exact_parts_and_their_certificate_survives(tmp_path):
    from packbench.build.catalog import get_recipe
    from packbench.build.prepare import prepare_dataset
    from packbench.datasets.store import load_dataset

    recipe = get_recipe("jigsaw16")
    cfg = recipe.prepare_config({"cut": {"n_pieces": 5, "n_instances": 1, "fill": 0.5, "tabs": 1.0}})
    shapes, sources = recipe.shapes([], None, cfg.seed, cfg)
    prepare_dataset(shapes, tmp_path / "jig", cfg, name=recipe.name, sources=sources, workers=0, progress=False)
    ds = load_dataset(tmp_path / "jig")
    assert any(not o.source["params"]["convex"] for o in ds.objects)
    assert {o.qa["decomposition"] for o in ds.objects} == {"source-parts"}
    report = build_instances(tmp_path / "jig", cfg)
    assert (report.n_emitted, report.dropped) == (1, [])


def test_build_instances__cut_arrival_offers_each_piece_in_its_cut_orientation(tmp_path, monkeypatch):
    from packbench.build.catalog import get_recipe
    from packbench.build.prepare import prepare_dataset
    from packbench.datasets.sequences import UniformGenerator
    from packbench.datasets.store import load_dataset
    from packbench.datasets.verify import verify_dataset
    from packbench.env.core import PackingCore
    from packbench.env.factory import env_config_for
    from packbench.types import drawable_poses

    monkeypatch.setenv("PACKBENCH_HOME", str(tmp_path / "home"))
    recipe = get_recipe("cut")
    cfg = recipe.prepare_config({"cut": {"n_pieces": 4, "n_instances": 1, "fill": 0.5, "arrival": "cut"}})
    shapes, sources = recipe.shapes([], None, cfg.seed, cfg)
    prepare_dataset(shapes, tmp_path / "c", cfg, name=recipe.name, sources=sources, env_hints=recipe.env_hints,
                    workers=0, progress=False)
    ds = load_dataset(tmp_path / "c")
    assert build_instances(tmp_path / "c", cfg).n_emitted == 1
    assert verify_dataset(tmp_path / "c")[1] == []  # a rigid pose, FLB corner at the origin
    seqs, _, certs = load_certificates(ds)
    core = PackingCore(ds, env_config_for(ds))
    for it in seqs[0].items:
        poses = ds.object(it.object).poses
        flagged = [k for k, p in enumerate(poses) if p.source_orientation]
        assert flagged == [len(poses) - 1] and it.pose == flagged[0]  # one more pose, after the stable ones
        assert drawable_poses(poses) == list(range(len(poses) - 1))
        assert poses[it.pose].probability == 0.0 and "source orientation" in poses[it.pose].evidence.note
        # at rotation 0 the piece takes its certificate orientation; the offset is a translation
        cert = next(np.asarray(p["transform"]) for p in certs[0]["pieces"] if p["object"] == it.object)
        maps = core.object_maps(it)[0]
        assert np.allclose(maps.transform[:3, :3], cert[:3, :3], atol=1e-12)
    # the emitters never draw the cut orientation
    gen = UniformGenerator(ds.objects, ds.container)
    rng = np.random.default_rng(0)
    drawn = [it for _ in range(20) for it in gen(rng).items]
    assert not any(ds.object(it.object).poses[it.pose].source_orientation for it in drawn)
