"""Online problem instances: sequence generators (docs/method/protocol.md), after Jumanji's ``bin_pack/generator.py``.

A :class:`SequenceGenerator` maps a ``numpy.random.Generator`` to an :class:`ItemSequence`.
Concrete generators:

* :class:`UniformGenerator` — a shape uniformly, then one of its kept stable poses uniformly
  (bootstrap sampling, with replacement), then a uniform yaw; the paper's default emitter.
* :class:`CategoryGenerator` — Kitchen: a category uniformly, then an object of it uniformly, in
  its *most stable* pose (highest quasi-static probability).
* :class:`FileGenerator` — replays sequences from a JSON-lines file.

Each generator draws until the summed object volume exceeds ``margin`` times the container
volume plus ``extra_items`` more objects, so an episode (even with a buffer of K) never runs out
of objects before the bin is full.

Shapes: :func:`select_shapes` restricts a generator to the *seen* or *unseen* shapes of a
seeded held-out split (:class:`~packbench.config.ShapeSplitConfig`), per category where the
dataset's emitter is the category one; :func:`shape_split_record` is what sequence files and
run folders record of it.

Seeds: sequence ``i`` of split ``s`` uses ``SeedSequence(seed, spawn_key=(SPLITS[s], i))``, so
train and test streams are disjoint by construction (:func:`assert_disjoint` checks it) and a
sequence does not depend on how many others are drawn. This module needs numpy only — no
PyBullet, no torch.
"""

from __future__ import annotations

import abc
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from packbench._io import atomic_write_text, canonical_json
from packbench.types import Container, Item, ItemSequence, PreparedObject, drawable_poses

__all__ = [
    "SPLITS",
    "SequenceGenerator",
    "UniformGenerator",
    "CategoryGenerator",
    "FileGenerator",
    "generate_sequences",
    "sequence_rng",
    "sequences_sha256",
    "write_sequences",
    "read_sequences",
    "sequence_header",
    "assert_disjoint",
    "SequenceFileError",
    "held_out_shapes",
    "select_shapes",
    "shape_split_record",
]

#: Seed-stream keys of the splits; never reuse a key for another split.
SPLITS = {"test": 0, "train": 1, "validation": 2}

_FORMAT = "packbench-sequences"
_FORMAT_VERSION = 1


class SequenceFileError(ValueError):
    """A sequence file is malformed or its content does not match its recorded hash."""


def sequence_rng(seed: int, index: int, split: str = "test") -> np.random.Generator:
    """The generator for sequence ``index`` of ``split`` under master ``seed``."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(SPLITS[split], int(index))))


class SequenceGenerator(abc.ABC):
    """Abstract emitter of online packing problems."""

    #: dataset name recorded in the emitted sequences
    dataset: str = ""

    @abc.abstractmethod
    def __call__(self, rng: np.random.Generator) -> ItemSequence:
        """Draw one sequence using only ``rng``."""


@dataclass
class _VolumeBudget:
    """Stop rule shared by the generators: Σ volume > margin · V(C), then ``extra_items`` more."""

    container: Container
    margin: float = 1.25
    extra_items: int = 10

    def draw(self, rng: np.random.Generator, pick, volume_of) -> tuple[Item, ...]:
        items: list[Item] = []
        total, extra = 0.0, 0
        target = self.margin * self.container.volume
        while extra < self.extra_items:
            item = pick(rng)
            items.append(item)
            total += volume_of(item.object)
            if total > target:
                extra += 1
            if len(items) > 100_000:  # tiny objects in a huge bin: refuse rather than hang
                raise ValueError("sequence exceeds 100000 items; objects too small for the container")
        return tuple(items)


def _yaw(rng: np.random.Generator) -> float:
    # Rounded to the precision of the JSON-lines format, so a written and re-read test set is
    # bit-identical to the generated one.
    return round(float(rng.uniform(0.0, 2.0 * math.pi)), 12)


class UniformGenerator(SequenceGenerator):
    """Shape uniform, then pose uniform (bootstrap, with replacement), then yaw uniform (docs/method/protocol.md).

    Args:
        objects: the dataset's prepared objects (each with at least one pose).
        container: the bin the sequences are meant for (sets the volume budget).
        margin: stop once Σ volume exceeds ``margin`` times the bin volume ...
        extra_items: ... and then draw this many more (covers a buffer of that size).
        dataset: dataset name recorded in each sequence.
    """

    def __init__(
        self,
        objects: Sequence[PreparedObject],
        container: Container = Container(),
        margin: float = 1.25,
        extra_items: int = 10,
        dataset: str = "",
    ):
        if not objects:
            raise ValueError("UniformGenerator needs at least one object")
        self.objects = list(objects)
        self._poses = {o.name: drawable_poses(o.poses) for o in self.objects}
        if any(not p for p in self._poses.values()):
            raise ValueError("UniformGenerator: objects without a drawable pose: "
                             + ", ".join(n for n, p in self._poses.items() if not p))
        self._volume = {o.name: o.volume for o in self.objects}
        self.budget = _VolumeBudget(container, margin, extra_items)
        self.dataset = dataset

    def _pick(self, rng: np.random.Generator) -> Item:
        obj = self.objects[int(rng.integers(len(self.objects)))]
        poses = self._poses[obj.name]
        return Item(obj.name, poses[int(rng.integers(len(poses)))], _yaw(rng))

    def __call__(self, rng: np.random.Generator) -> ItemSequence:
        """Draw items (object, pose, yaw) until the volume budget is spent; uses only ``rng``."""
        return ItemSequence(self.budget.draw(rng, self._pick, self._volume.__getitem__), dataset=self.dataset)


class CategoryGenerator(SequenceGenerator):
    """Kitchen emitter: category uniform, object of it uniform, its most stable pose (docs/method/protocol.md).

    Objects without a category are ignored; at least one category is required. ``categories``
    restricts and orders the categories (default: all, sorted).
    """

    def __init__(
        self,
        objects: Sequence[PreparedObject],
        container: Container = Container(),
        categories: Sequence[str] | None = None,
        margin: float = 1.25,
        extra_items: int = 10,
        dataset: str = "",
    ):
        by_cat: dict[str, list[PreparedObject]] = {}
        for o in objects:
            if o.category:
                by_cat.setdefault(o.category, []).append(o)
        cats = sorted(by_cat) if categories is None else list(categories)
        missing = [c for c in cats if c not in by_cat]
        if not cats or missing:
            raise ValueError(
                f"CategoryGenerator: categories {missing or cats} have no object; "
                f"dataset categories: {sorted(by_cat) or 'none'}"
            )
        self.categories = cats
        self.by_cat = {c: by_cat[c] for c in cats}
        # Most stable pose = highest probability; ties -> lowest index (deterministic).
        self._best_pose = {
            o.name: max(drawable_poses(o.poses), key=lambda k: (o.poses[k].probability, -k))
            for c in cats for o in by_cat[c]
        }
        self._volume = {o.name: o.volume for c in cats for o in by_cat[c]}
        self.budget = _VolumeBudget(container, margin, extra_items)
        self.dataset = dataset

    def _pick(self, rng: np.random.Generator) -> Item:
        cat = self.categories[int(rng.integers(len(self.categories)))]
        members = self.by_cat[cat]
        obj = members[int(rng.integers(len(members)))]
        return Item(obj.name, self._best_pose[obj.name], _yaw(rng))

    def __call__(self, rng: np.random.Generator) -> ItemSequence:
        """Draw items (category, object, its most stable pose, yaw) until the volume budget is spent."""
        return ItemSequence(self.budget.draw(rng, self._pick, self._volume.__getitem__), dataset=self.dataset)


class FileGenerator(SequenceGenerator):
    """Replays the sequences of a JSON-lines file in order (cycling), ignoring ``rng``.

    Use :func:`read_sequences` directly to get the whole list and its hash.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.sequences, self.sha256, _ = read_sequences(self.path)
        if not self.sequences:
            raise SequenceFileError(f"{self.path}: holds no sequence")
        self.dataset = self.sequences[0].dataset
        self._next = 0

    def __call__(self, rng: np.random.Generator | None = None) -> ItemSequence:
        """The file's next sequence, from the first again after the last; ``rng`` is not used."""
        seq = self.sequences[self._next % len(self.sequences)]
        self._next += 1
        return seq


def generate_sequences(gen: SequenceGenerator, n: int, seed: int, split: str = "test") -> list[ItemSequence]:
    """Draw ``n`` sequences of ``split``; sequence ``i`` depends only on (seed, split, i)."""
    out = []
    for i in range(int(n)):
        seq = gen(sequence_rng(seed, i, split))
        out.append(ItemSequence(seq.items, seed=int(seed), sequence_id=i, dataset=seq.dataset))
    return out


def _canonical_lines(sequences: Iterable[ItemSequence]) -> list[str]:
    return [canonical_json(s.to_json()) for s in sequences]


def sequences_sha256(sequences: Iterable[ItemSequence]) -> str:
    """SHA-256 (hex) of the canonical JSON lines of the sequences, in order."""
    h = hashlib.sha256()
    for line in _canonical_lines(sequences):
        h.update(line.encode())
        h.update(b"\n")
    return h.hexdigest()


def write_sequences(path: str | Path, sequences: Sequence[ItemSequence], meta: dict | None = None) -> str:
    """Write a test set as JSON lines: a header line, then one sequence per line. Returns the hash.

    The header holds the format, the SHA-256 of the canonical content lines, the count and
    ``meta`` (dataset, generator, seed, split). Written atomically.
    """
    lines = _canonical_lines(sequences)
    sha = sequences_sha256(sequences)
    header = {"format": _FORMAT, "version": _FORMAT_VERSION, "sha256": sha, "n": len(lines), **(meta or {})}
    atomic_write_text(path, "\n".join([canonical_json(header), *lines]) + "\n")
    return sha


def sequence_header(dataset, generator: str, seed: int, split: str, shapes=None) -> dict:
    """Header of a generated set: what it was made from, and how.

    It includes the dataset build's ``content_hash``, which ``packbench eval --sequences`` checks,
    and, with ``shapes`` (a :class:`~packbench.config.ShapeSplitConfig`), the shape subset the set
    draws from (:func:`shape_split_record`).
    """
    head = {"dataset": dataset.name, "dataset_config_hash": dataset.config_hash,
            "dataset_content_hash": dataset.content_hash, "generator": generator, "seed": seed, "split": split}
    if shapes is not None:
        head["shapes"] = shape_split_record(dataset, shapes)
    return head


def read_sequences(path: str | Path) -> tuple[list[ItemSequence], str, dict]:
    """Read a file written by :func:`write_sequences`; returns ``(sequences, sha256, header)``.

    The header line is required: without it neither the content hash nor the dataset build the
    set was made from could be checked.

    Raises:
        SequenceFileError: naming the file (and line), for a missing header, another format
            version, malformed JSON, a bad record, or a content hash that differs from the header's.
    """
    path = Path(path)
    try:
        raw = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SequenceFileError(f"{path}: cannot read ({exc})") from exc
    header: dict | None = None
    seqs: list[ItemSequence] = []
    for lineno, line in enumerate(raw, 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SequenceFileError(f"{path}:{lineno}: not JSON ({exc.msg})") from exc
        if header is None:
            if not (isinstance(d, dict) and d.get("format") == _FORMAT):
                raise SequenceFileError(
                    f"{path}:{lineno}: no header line (a first line with \"format\": \"{_FORMAT}\"), so the "
                    f"file's content hash and the dataset build it was made from cannot be checked; regenerate "
                    f"it with `packbench sequences`")
            if d.get("version") != _FORMAT_VERSION:
                raise SequenceFileError(f"{path}:{lineno}: format version {d.get('version')!r}, but this packbench "
                                        f"reads version {_FORMAT_VERSION}")
            header = d
            continue
        try:
            seqs.append(ItemSequence.from_json(d))
        except (KeyError, TypeError, ValueError) as exc:
            raise SequenceFileError(f"{path}:{lineno}: not a sequence record ({exc!r})") from exc
    if header is None:
        raise SequenceFileError(f"{path}: empty (no header line); regenerate it with `packbench sequences`")
    sha = sequences_sha256(seqs)
    if header.get("sha256") != sha:
        raise SequenceFileError(
            f"{path}: content hash {sha[:12]}… differs from header {str(header.get('sha256'))[:12]}…")
    return seqs, sha, header


def read_sequences_for(path: str | Path, ds) -> tuple[list[ItemSequence], str, dict]:
    """:func:`read_sequences`, refusing a file made from another build of the dataset ``ds``.

    Raises:
        SequenceFileError: as :func:`read_sequences`; when the header records no dataset content
            hash; or when it differs from ``ds.content_hash`` (the (object, pose) references would
            point elsewhere).
    """
    seqs, sha, header = read_sequences(path)
    made_from = header.get("dataset_content_hash")
    if made_from is None:
        raise SequenceFileError(f"{path}: its header records no dataset_content_hash, so it cannot be checked "
                                f"against the build in {ds.root}; regenerate the set with `packbench sequences`")
    if made_from != ds.content_hash:
        raise SequenceFileError(f"{path}: made from a {header.get('dataset')} build of content hash "
                                f"{made_from}, but {ds.root} has content hash {ds.content_hash} (its objects, "
                                f"poses or files differ, so the (object, pose) references may point elsewhere); "
                                f"regenerate the set with `packbench sequences` "
                                f"or evaluate on the dataset it came from")
    return seqs, sha, header


#: spawn-key root of the shape split's streams (distinct from every sequence split's key)
_SHAPE_STREAM = 1000


def _group_key(category: str | None) -> int:
    """A stable integer for a category name (Python's ``hash`` of a str changes per process)."""
    return int.from_bytes(hashlib.sha256(str(category or "").encode()).digest()[:4], "big")


def held_out_shapes(objects: Sequence[PreparedObject], fraction: float, seed: int,
                    by_category: bool) -> frozenset[str]:
    """The names of the shapes held out (*unseen*) by a seeded split.

    Args:
        objects: the dataset's prepared objects.
        fraction: share held out per group, in (0, 1).
        seed: the split's seed.
        by_category: split each category on its own (objects without one form one group),
            so every category keeps seen and unseen shapes; else one group of all objects.

    Returns:
        The held-out names: in each group of n >= 2 shapes, round(fraction * n) of them (at
        least 1, at most n - 1), drawn without replacement from the group's names in sorted
        order with a generator keyed by (seed, group). The result depends only on the names,
        categories, ``fraction`` and ``seed``: not on object order, other groups or the
        process, so the split is the same in every run.
    """
    groups: dict[str | None, list[str]] = {}
    for o in objects:
        groups.setdefault(o.category if by_category else None, []).append(o.name)
    out: set[str] = set()
    for cat, names in groups.items():
        names = sorted(names)
        n = len(names)
        if n < 2:
            continue
        k = min(max(int(math.floor(fraction * n + 0.5)), 1), n - 1)
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_SHAPE_STREAM, _group_key(cat))))
        out.update(names[i] for i in rng.choice(n, size=k, replace=False))
    return frozenset(out)


def _by_category(dataset) -> bool:
    """Whether the dataset's split is per category: its own emitter is the category one (Kitchen)."""
    return str(dataset.sequence_generator).startswith("category")


def select_shapes(dataset, split) -> list[PreparedObject]:
    """The dataset's objects in ``split.subset`` (``all``, ``seen``, ``unseen``) of the seeded split.

    Args:
        dataset: a :class:`~packbench.datasets.store.PreparedDataset`.
        split: a :class:`~packbench.config.ShapeSplitConfig`.

    Raises:
        ValueError: the subset is empty (a dataset of one shape has no unseen shape).
    """
    if split.subset == "all":
        return list(dataset.objects)
    held = held_out_shapes(dataset.objects, split.fraction, split.seed, _by_category(dataset))
    keep = [o for o in dataset.objects if (o.name in held) == (split.subset == "unseen")]
    if not keep:
        raise ValueError(f"dataset {dataset.name!r}: the {split.subset} shapes of the split (fraction "
                         f"{split.fraction:g}, seed {split.seed}) are none: {len(dataset.objects)} shape(s) cannot "
                         f"be split")
    return keep


def shape_split_record(dataset, split) -> dict:
    """What a sequence file or run folder records of the shape split (``{"subset": "all"}`` for no split).

    Returns:
        ``{"subset", "fraction", "seed", "by_category", "n_shapes", "held_out"}``: the held-out
        names sorted; ``n_shapes`` the shapes the subset draws from.
    """
    if split.subset == "all":
        return {"subset": "all", "n_shapes": len(dataset.objects)}
    held = held_out_shapes(dataset.objects, split.fraction, split.seed, _by_category(dataset))
    return {"subset": split.subset, "fraction": split.fraction, "seed": split.seed,
            "by_category": _by_category(dataset), "n_shapes": len(select_shapes(dataset, split)),
            "held_out": sorted(held)}


def assert_disjoint(a: Iterable[ItemSequence], b: Iterable[ItemSequence]) -> None:
    """Raise ``ValueError`` if any sequence (by item content) occurs in both collections."""
    key = lambda s: canonical_json([[i.object, i.pose, round(i.yaw, 12)] for i in s.items])  # noqa: E731
    shared = {key(s) for s in a} & {key(s) for s in b}
    if shared:
        raise ValueError(f"{len(shared)} sequence(s) occur in both sets; train and test must be disjoint")
