import json

import numpy as np
import pytest

from packbench.datasets.sequences import (
    CategoryGenerator,
    FileGenerator,
    SequenceFileError,
    UniformGenerator,
    assert_disjoint,
    generate_sequences,
    read_sequences,
    read_sequences_for,
    sequence_rng,
    write_sequences,
)
from packbench.types import Container, PreparedObject, StablePose


def _obj(name, volume, n_poses, category=None, probs=None):
    probs = probs or [1.0 / n_poses] * n_poses
    poses = tuple(StablePose(np.eye(4), p) for p in probs)
    return PreparedObject(name, volume, (0.1, 0.1, 0.1), poses, f"m/{name}", f"p/{name}", f"q/{name}", 1, category)


OBJECTS = [_obj("a", 1e-3, 2), _obj("b", 2e-3, 3), _obj("c", 5e-4, 1)]


def test_uniform_generator__volume_budget_and_valid_refs():
    c = Container()
    gen = UniformGenerator(OBJECTS, c, margin=1.25, extra_items=5)
    seq = gen(np.random.default_rng(0))
    vols = {o.name: o.volume for o in OBJECTS}
    npose = {o.name: len(o.poses) for o in OBJECTS}
    cum = np.cumsum([vols[i.object] for i in seq.items])
    first_over = int(np.argmax(cum > 1.25 * c.volume))
    assert len(seq) == first_over + 5
    assert all(0 <= i.pose < npose[i.object] and 0 <= i.yaw < 2 * np.pi for i in seq.items)


def test_uniform_generator__shapes_and_poses_are_uniform():
    gen = UniformGenerator(OBJECTS, Container(), extra_items=1)
    items = [it for s in generate_sequences(gen, 30, seed=1) for it in s.items]
    counts = {n: sum(i.object == n for i in items) for n in "abc"}
    assert all(abs(c / len(items) - 1 / 3) < 0.05 for c in counts.values())
    b_poses = np.bincount([i.pose for i in items if i.object == "b"], minlength=3) / counts["b"]
    assert np.allclose(b_poses, 1 / 3, atol=0.06)


def test_generate_sequences__same_seed_same_sequences_and_prefix_stable():
    gen = UniformGenerator(OBJECTS, Container())
    a = generate_sequences(gen, 5, seed=7)
    b = generate_sequences(gen, 3, seed=7)
    assert [s.items for s in a[:3]] == [s.items for s in b]
    assert a[0].items != generate_sequences(gen, 1, seed=8)[0].items


def test_generate_sequences__train_and_test_streams_are_disjoint():
    gen = UniformGenerator(OBJECTS, Container())
    test = generate_sequences(gen, 50, seed=0, split="test")
    train = generate_sequences(gen, 50, seed=0, split="train")
    assert_disjoint(test, train)
    with pytest.raises(ValueError, match="both sets"):
        assert_disjoint(test, test[:3])


def test_category_generator__uniform_category_most_stable_pose():
    objs = [_obj("bowl1", 1e-3, 2, "bowl", [0.3, 0.7]), _obj("board1", 1e-3, 2, "board", [0.9, 0.1]),
            _obj("f1", 1e-4, 3, "fruit", [0.2, 0.2, 0.6]), _obj("f2", 1e-4, 1, "fruit")]
    gen = CategoryGenerator(objs, Container(), extra_items=1)
    items = [it for s in generate_sequences(gen, 20, seed=3) for it in s.items]
    best = {"bowl1": 1, "board1": 0, "f1": 2, "f2": 0}
    assert all(i.pose == best[i.object] for i in items)
    cat = {o.name: o.category for o in objs}
    frac = {c: sum(cat[i.object] == c for i in items) / len(items) for c in ("bowl", "board", "fruit")}
    assert all(abs(f - 1 / 3) < 0.06 for f in frac.values())
    with pytest.raises(ValueError, match="have no object"):
        CategoryGenerator(objs, categories=["cup"])


def test_sequence_file__round_trip_and_hash(tmp_path):
    gen = UniformGenerator(OBJECTS, Container(), dataset="toy")
    seqs = generate_sequences(gen, 4, seed=2)
    path = tmp_path / "test.jsonl"
    sha = write_sequences(path, seqs, {"seed": 2})
    back, sha2, header = read_sequences(path)
    assert sha == sha2 == header["sha256"] and header["seed"] == 2
    assert [s.items for s in back] == [s.items for s in seqs]
    assert FileGenerator(path)(None).items == seqs[0].items


def test_sequence_file__tampered_content_is_detected(tmp_path):
    gen = UniformGenerator(OBJECTS, Container())
    path = tmp_path / "t.jsonl"
    write_sequences(path, generate_sequences(gen, 2, seed=0))
    lines = path.read_text().splitlines()
    rec = json.loads(lines[1])
    rec["items"][0][1] = 99
    lines[1] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SequenceFileError, match="content hash"):
        read_sequences(path)
    path.write_text("{not json\n")
    with pytest.raises(SequenceFileError, match=r"t.jsonl:1: not JSON"):
        read_sequences(path)


def test_sequence_rng__independent_of_global_state():
    np.random.seed(0)
    a = sequence_rng(1, 2).random()
    np.random.seed(123)
    assert sequence_rng(1, 2).random() == a


def test_read_sequences__refuses_a_file_whose_header_line_was_deleted(tmp_path):
    path = tmp_path / "t.jsonl"
    write_sequences(path, generate_sequences(UniformGenerator(OBJECTS, Container()), 2, seed=0),
                    {"dataset": "toy", "dataset_content_hash": "0123456789abcdef"})
    path.write_text("\n".join(path.read_text().splitlines()[1:]) + "\n")
    ds = type("Ds", (), {"root": tmp_path, "content_hash": "0123456789abcdef"})()
    for read in (read_sequences, lambda p: read_sequences_for(p, ds), FileGenerator):
        with pytest.raises(SequenceFileError, match=r"t\.jsonl:1: no header line"):
            read(path)
    path.write_text("")
    with pytest.raises(SequenceFileError, match=r"t\.jsonl: empty \(no header line\)"):
        read_sequences(path)


def test_read_sequences_for__refuses_a_header_without_the_dataset_content_hash(tmp_path):
    path = tmp_path / "t.jsonl"
    write_sequences(path, generate_sequences(UniformGenerator(OBJECTS, Container()), 2, seed=0), {"seed": 0})
    ds = type("Ds", (), {"root": tmp_path, "content_hash": "0123456789abcdef"})()
    with pytest.raises(SequenceFileError, match=r"t\.jsonl: its header records no dataset_content_hash"):
        read_sequences_for(path, ds)


# --------------------------------------------------------------------------- the unseen-shape split
def _kitchen_like():
    """Three categories of 10, 5 and 2 shapes, and one shape without a category."""
    objs = [_obj(f"bowl{i}", 1e-3, 1, "bowl") for i in range(10)]
    objs += [_obj(f"cup{i}", 1e-3, 1, "cup") for i in range(5)]
    objs += [_obj(f"pan{i}", 1e-3, 1, "pan") for i in range(2)]
    return objs + [_obj("loner", 1e-3, 1)]


def test_held_out_shapes__twenty_percent_per_category_seeded_and_order_free():
    from packbench.datasets.sequences import held_out_shapes

    objs = _kitchen_like()
    held = held_out_shapes(objs, 0.2, 0, by_category=True)
    per_cat = {c: sum(1 for o in objs if o.category == c and o.name in held) for c in ("bowl", "cup", "pan")}
    assert per_cat == {"bowl": 2, "cup": 1, "pan": 1} and "loner" not in held  # a lone shape is never held out
    assert held_out_shapes(list(reversed(objs)), 0.2, 0, by_category=True) == held  # input order does not matter
    assert held_out_shapes(objs[:10], 0.2, 0, by_category=True) == {n for n in held if n.startswith("bowl")}
    others = {held_out_shapes(objs, 0.2, s, by_category=True) for s in range(1, 6)}
    assert any(h != held for h in others)  # the seed chooses the split
    flat = held_out_shapes(objs, 0.2, 0, by_category=False)
    assert len(flat) == 4  # round(0.2 * 18) over all shapes at once


def test_held_out_shapes__same_split_in_another_process():
    import subprocess
    import sys

    from packbench.datasets.sequences import held_out_shapes

    code = ("import json, sys; sys.path.insert(0, 'tests/datasets'); from test_sequences import _kitchen_like; "
            "from packbench.datasets.sequences import held_out_shapes; "
            "print(json.dumps(sorted(held_out_shapes(_kitchen_like(), 0.2, 3, True))))")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={**__import__("os").environ, "PYTHONHASHSEED": "12345"})
    assert json.loads(other.stdout) == sorted(held_out_shapes(_kitchen_like(), 0.2, 3, True))


def test_select_shapes__seen_and_unseen_are_disjoint_and_cover_the_dataset(blockout_dataset):
    from packbench.config import ShapeSplitConfig
    from packbench.datasets.sequences import select_shapes, shape_split_record
    from packbench.env.factory import make_generator

    ds = blockout_dataset
    seen = {o.name for o in select_shapes(ds, ShapeSplitConfig("seen"))}
    unseen = {o.name for o in select_shapes(ds, ShapeSplitConfig("unseen"))}
    assert not seen & unseen and seen | unseen == {o.name for o in ds.objects}
    assert len(unseen) == round(0.2 * len(ds.objects))  # BlockOut has no categories: one flat split
    rec = shape_split_record(ds, ShapeSplitConfig("unseen"))
    assert rec["held_out"] == sorted(unseen) and rec["by_category"] is False and rec["n_shapes"] == len(unseen)
    gen, _ = make_generator(ds, shapes=ShapeSplitConfig("unseen"))
    drawn = {it.object for s in generate_sequences(gen, 5, 0) for it in s.items}
    assert drawn <= unseen


def test_shape_split_config__refuses_a_fraction_outside_zero_one():
    from packbench.config import ConfigError, ShapeSplitConfig

    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ConfigError, match="ShapeSplitConfig.fraction"):
            ShapeSplitConfig("seen", bad)
    with pytest.raises(ConfigError, match="ShapeSplitConfig.subset"):
        ShapeSplitConfig("some")
