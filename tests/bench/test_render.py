import numpy as np


def test_render_beside_certificate__the_packing_and_the_certificate_side_by_side(cut_dataset, tmp_path, monkeypatch):
    from PIL import Image

    from packbench.bench.render import render_beside_certificate
    from packbench.bench.runner import EvalConfig, evaluate

    ds, _, _ = cut_dataset
    monkeypatch.setenv("PACKBENCH_HOME", str(ds.root.parents[1]))  # the run records the dataset by name
    evaluate(EvalConfig(dataset=str(ds.root), methods=("blbf",), n=1, workers=0), tmp_path / "run", progress=False)
    path = render_beside_certificate(tmp_path / "run", 0, "blbf", size=(64, 48))
    img = np.asarray(Image.open(path))
    assert path.name == "render_blbf-v0_0_certificate.png" and img.shape[:2] == (48, 128)
    assert not np.array_equal(img[:, :64], img[:, 64:])  # the certificate fills the bin, the packing does not


def test_render_beside_certificate__nothing_for_sequences_that_are_not_the_instances(cut_dataset, tmp_path,
                                                                                   monkeypatch):
    from packbench.bench.render import render_beside_certificate
    from packbench.bench.runner import EvalConfig, evaluate

    ds, _, _ = cut_dataset
    monkeypatch.setenv("PACKBENCH_HOME", str(ds.root.parents[1]))  # the run records the dataset by name
    evaluate(EvalConfig(dataset=str(ds.root), methods=("blbf",), n=1, generator="uniform", workers=0,
                        env={"sim": {"mode": "kinematic"}}), tmp_path / "run", progress=False)
    assert render_beside_certificate(tmp_path / "run", 0, "blbf", size=(64, 48)) is None
