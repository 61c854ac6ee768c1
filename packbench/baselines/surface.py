"""A tuned surface evaluation: the one-step heuristic whose weights are learned per dataset.

Every candidate is scored by a weighted sum of features of the container heightmap *after* the
placement (lower is better), the way well-tuned Tetris evaluators are built: HM's increase of
the summed heightmap plus seven terms that see what HM cannot — trapped gaps under the object,
contact with walls and neighbours, ruggedness, pits, and space no object of the dataset can
reach. With the weight vector ``(1, 0, ..., 0)`` it is HM. The weights are tuned by the
cross-entropy method on training sequences only (:mod:`packbench.bench.tune`,
``packbench tune --dataset D``) and shipped per dataset; a dataset without tuned weights is
refused, never scored with defaults.

Features (``H`` the heightmap before, ``H'`` after; volumes as fractions of the container
volume, heights as fractions of ``Sz``; all computed on the docs/method/candidates.md placement model, i.e. the
object lands at ``lz`` and does not move):

* ``hm``: ``Σ (H' − H)``, the volume added as seen from the top (HM's score);
* ``landing``: the landing height ``lz``;
* ``max_height``: ``max H'``;
* ``buried``: the volume trapped between the object's bottom and ``H`` under its footprint;
* ``contact``: the fraction of the object's side area (per footprint-boundary cell face,
  ``top − bottom`` high) that touches a wall or a neighbouring column (enter with a negative
  weight to reward it);
* ``bumpiness``: the change of ``Σ |H'(c) − H'(c')|`` over 4-neighbouring cells;
* ``wells``: the volume of one-cell pits of ``H'`` (cells below all four neighbours; a wall counts
  as high);
* ``dead_space``: the volume under ``C(c) = min over the r x r windows that contain c of the
  window's max of H'``, minus ``H'``: space that an object of footprint r x r cells (``reach``,
  the dataset's smallest footprint) can never fill.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from packbench.baselines.base import OrderPolicy, ScoredMethod
from packbench.types import Candidates, Observation

__all__ = ["FEATURES", "SurfaceWeights", "surface_features", "SurfaceEval", "weights_path", "shipped_weights_dir"]

#: the feature names, in the order of a weight vector
FEATURES = ("hm", "landing", "max_height", "buried", "contact", "bumpiness", "wells", "dead_space")
_FORMAT = "packbench-surface-weights"


@dataclass(frozen=True)
class SurfaceWeights:
    """Tuned weights of :class:`SurfaceEval` for one dataset.

    Attributes:
        weights: one float per :data:`FEATURES` entry.
        reach: footprint side in cells of the ``dead_space`` feature (>= 1).
        dataset: the dataset they were tuned on (name); ``meta``: how (tuning record).
    """

    weights: tuple[float, ...]
    reach: int
    dataset: str = ""
    meta: dict | None = None

    def __post_init__(self) -> None:
        if len(self.weights) != len(FEATURES) or not all(np.isfinite(self.weights)):
            raise ValueError(f"SurfaceWeights: need {len(FEATURES)} finite weights ({', '.join(FEATURES)}), "
                             f"got {self.weights!r}")
        if int(self.reach) < 1:
            raise ValueError(f"SurfaceWeights.reach: need >= 1 cell, got {self.reach!r}")

    def to_json(self) -> dict:
        """The weights file's JSON object (format, feature names, weights, reach, provenance)."""
        return {"format": _FORMAT, "features": list(FEATURES), "weights": [float(w) for w in self.weights],
                "reach": int(self.reach), "dataset": self.dataset, "meta": self.meta or {}}

    @classmethod
    def read(cls, path: str | Path) -> "SurfaceWeights":
        """Read a weights file, naming it in every error."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read surface weights ({exc})") from exc
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise ValueError(f"{path}: not a {_FORMAT} file")
        if list(d.get("features", [])) != list(FEATURES):
            raise ValueError(f"{path}: features {d.get('features')} differ from this packbench's {list(FEATURES)}")
        try:
            return cls(tuple(float(w) for w in d["weights"]), int(d["reach"]), str(d.get("dataset", "")),
                       dict(d.get("meta") or {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: malformed surface weights ({exc})") from exc

    def identity(self) -> str:
        """Hash of what the scores depend on (weights and reach), for run-folder setup guards."""
        blob = json.dumps([[round(float(w), 12) for w in self.weights], int(self.reach)]).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def shipped_weights_dir() -> Path:
    """The package's folder of tuned weights, ``packbench/baselines/weights``."""
    return Path(__file__).resolve().parent / "weights"


def weights_path(dataset: str) -> Path:
    """Where the weights for the dataset named ``dataset`` (its manifest name) are looked up.

    A file tuned under the data root (``<data root>/tuned/surface-<dataset>.json``, written by
    ``packbench tune``) if present, else the shipped
    ``packbench/baselines/weights/surface-<dataset>.json``.
    """
    from packbench.paths import data_root

    own = data_root() / "tuned" / f"surface-{dataset}.json"
    return own if own.exists() else shipped_weights_dir() / f"surface-{dataset}.json"


def _cells(maps) -> tuple[np.ndarray, np.ndarray]:
    """Footprint cells ``(i, j)`` of an object map, (c,) int64 each."""
    i, j = np.nonzero(maps.covered)
    return i.astype(np.int64), j.astype(np.int64)


def _after(H: np.ndarray, maps, x: np.ndarray, y: np.ndarray, lz: np.ndarray) -> np.ndarray:
    """(n, nx, ny) heightmaps after placing the object at each ``(x, y, lz)`` (cells, metres)."""
    ci, cj = np.nonzero(np.isfinite(maps.top))
    Hp = np.repeat(H[None], len(x), axis=0)
    k = np.arange(len(x))[:, None]
    gx, gy = x[:, None] + ci[None, :], y[:, None] + cj[None, :]
    Hp[k, gx, gy] = np.maximum(Hp[k, gx, gy], lz[:, None] + maps.top[ci, cj].astype(np.float64)[None, :])
    return Hp


def _contact(H: np.ndarray, maps, x: np.ndarray, y: np.ndarray, lz: np.ndarray) -> np.ndarray:
    """(n,) fraction of the object's side area touching a wall or a neighbouring column."""
    nx, ny = H.shape
    cov = maps.covered
    w, l = cov.shape
    ci, cj = _cells(maps)
    fi, fj, ai, aj = [], [], [], []
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):  # boundary faces: the neighbour is not covered
        a, b = ci + di, cj + dj
        inner = (a >= 0) & (a < w) & (b >= 0) & (b < l)
        inner[inner] = cov[a[inner], b[inner]]
        fi.append(ci[~inner]), fj.append(cj[~inner]), ai.append(a[~inner]), aj.append(b[~inner])
    fi, fj, ai, aj = (np.concatenate(v) for v in (fi, fj, ai, aj))
    lo = maps.bottom[fi, fj].astype(np.float64)
    side = np.maximum(maps.top[fi, fj].astype(np.float64) - lo, 0.0)
    total = side.sum()
    gx, gy = x[:, None] + ai[None, :], y[:, None] + aj[None, :]
    wall = (gx < 0) | (gx >= nx) | (gy < 0) | (gy >= ny)
    hn = np.where(wall, np.inf, H[np.clip(gx, 0, nx - 1), np.clip(gy, 0, ny - 1)])
    touch = np.minimum(np.maximum(hn - (lz[:, None] + lo[None, :]), 0.0), side[None, :]).sum(axis=1)
    return touch / total if total > 0 else touch


def _bumpiness(Hs: np.ndarray) -> np.ndarray:
    return np.abs(np.diff(Hs, axis=-2)).sum(axis=(-2, -1)) + np.abs(np.diff(Hs, axis=-1)).sum(axis=(-2, -1))


def _wells(Hs: np.ndarray) -> np.ndarray:
    """Σ depth of one-cell pits (metres x cells); outside the bin counts as infinitely high."""
    P = np.pad(Hs, [(0, 0), (1, 1), (1, 1)], constant_values=np.inf)
    low = np.minimum(np.minimum(P[:, :-2, 1:-1], P[:, 2:, 1:-1]), np.minimum(P[:, 1:-1, :-2], P[:, 1:-1, 2:]))
    return np.clip(low - Hs, 0.0, None).sum(axis=(-2, -1))


def _dead_space(Hs: np.ndarray, reach: int, sz: float) -> np.ndarray:
    """Σ over cells of ``min(C, Sz) − H'`` (metres x cells), C as in the module docstring.

    Separable filters: the max over an r x r window is a max over r rows of a max over r
    columns; windows that leave the bin count as infinitely high. ``W[p]`` is the max of the
    window starting ``r // 2`` cells before ``p``; ``C[c]`` the min of ``W`` over the windows that
    contain ``c``, i.e. over ``p`` in ``[c - (r - 1 - r // 2), c + r // 2]`` (``origin`` shifts the
    min filter onto that range when r is even).
    """
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    r = int(min(reach, Hs.shape[1], Hs.shape[2]))
    o = -1 if r % 2 == 0 else 0
    W = Hs
    for axis in (1, 2):
        W = maximum_filter1d(W, r, axis=axis, mode="constant", cval=np.inf)
    C = W
    for axis in (1, 2):
        C = minimum_filter1d(C, r, axis=axis, mode="constant", cval=np.inf, origin=o)
    return np.clip(np.minimum(C, sz) - Hs, 0.0, None).sum(axis=(-2, -1))


def surface_features(H: np.ndarray, maps: Sequence, cands: Candidates, container, dh: float, reach: int) -> np.ndarray:
    """(N, len(FEATURES)) features of every candidate row (masked rows are NaN).

    Args:
        H: (nx, ny) container heightmap, metres.
        maps: the slot's :class:`~packbench.env.heightmap.ObjectMaps`, by rotation index.
        cands: the slot's candidate set.
        container: the bin (``sz`` and ``volume`` normalise the features).
        dh: cell size, metres.
        reach: footprint side (cells) of the ``dead_space`` feature.
    """
    H = np.asarray(H, np.float64)
    out = np.full((len(cands.mask), len(FEATURES)), np.nan)
    cell_vol = dh * dh / container.volume
    base_b, base_w, base_d = _bumpiness(H[None])[0], _wells(H[None])[0], _dead_space(H[None], reach, container.sz)[0]
    for r in np.unique(cands.rot_index[cands.mask]):
        m = maps[int(r)]
        rows = np.flatnonzero(cands.mask & (cands.rot_index == r))
        x, y = cands.cell[rows, 0].astype(np.int64), cands.cell[rows, 1].astype(np.int64)
        lz = cands.actions[rows, 3].astype(np.float64)
        Hp = _after(H, m, x, y, lz)
        ci, cj = _cells(m)
        under = H[x[:, None] + ci[None, :], y[:, None] + cj[None, :]]
        buried = np.maximum(0.0, lz[:, None] + m.bottom[ci, cj].astype(np.float64)[None, :] - under).sum(axis=1)
        out[rows] = np.stack([
            (Hp.sum(axis=(1, 2)) - H.sum()) * cell_vol,
            lz / container.sz,
            Hp.max(axis=(1, 2)) / container.sz,
            buried * cell_vol,
            _contact(H, m, x, y, lz),
            (_bumpiness(Hp) - base_b) / container.sz,
            (_wells(Hp) - base_w) * cell_vol,
            (_dead_space(Hp, reach, container.sz) - base_d) * cell_vol,
        ], axis=1)
    return out


def weights_notes(path: Path, weights: "SurfaceWeights", dataset, env_config=None) -> tuple[str, ...]:
    """What a run should say about the weights it loaded.

    A file under the data root shadowing the shipped one, weights tuned on another build of the
    dataset (another content hash), or tuned in an environment that differs from the run's
    ``env_config`` (physics mode and shape subset aside: tuning plays cheap physics on the
    training shapes by design).
    """
    notes = []
    shipped = shipped_weights_dir() / path.name
    if path.parent != shipped_weights_dir():
        notes.append(f"weights {path}, tuned under the data root" + (
            f" (they take precedence over the shipped {shipped})" if shipped.exists() else ""))
    tuned_on = (weights.meta or {}).get("dataset_content_hash")
    build = getattr(dataset, "content_hash", None)
    if tuned_on and build and tuned_on != build:
        notes.append(f"weights tuned on build {tuned_on} of dataset {dataset.name!r}; this build is "
                     f"{build} (same recipe, other geometry digits or settings)")
    tuned_env = ((weights.meta or {}).get("config") or {}).get("env")
    if env_config is not None and tuned_env is not None:
        from packbench.config import flatten, to_dict
        from packbench.env.factory import env_config_for

        then, now = flatten(to_dict(env_config_for(dataset, tuned_env))), flatten(to_dict(env_config))
        differ = [k for k in sorted(now) if now[k] != then.get(k) and k != "sim.mode" and not k.startswith("shapes.")]
        if differ:
            notes.append("tuned in another environment: " + ", ".join(f"env.{k} {then.get(k)!r} there, {now[k]!r} "
                                                                       f"here" for k in differ))
    return tuple(notes)


class SurfaceEval(ScoredMethod):
    """One-step argmin of the tuned surface evaluation (see the module docstring).

    Args:
        weights: tuned :class:`SurfaceWeights` (one per dataset).
        action_set: ``candidates`` (the candidate set; the default) or ``complete``.
        order: buffer ordering policy, as for every scored heuristic.
    """

    name = "surface"
    action_set = "candidates"
    run_settings = ("order", "env_config")
    #: what the run should say about the loaded weights (set by :meth:`for_dataset`)
    notes: tuple[str, ...] = ()

    def __init__(self, weights: SurfaceWeights, action_set: str | None = None, order: OrderPolicy | None = None):
        super().__init__(action_set=action_set, order=order)
        self.weights = weights
        self._w = np.asarray(weights.weights, np.float64)

    @classmethod
    def for_dataset(cls, dataset, env_config=None, **kwargs) -> "SurfaceEval":
        """The method with the tuned weights of ``dataset``.

        ``dataset`` is a :class:`~packbench.datasets.store.PreparedDataset`; the weights are found
        by its manifest name (see :func:`weights_path`). With the run's ``env_config``, the
        settings it differs in from the tuning environment are named in :attr:`notes`.

        Raises:
            ValueError: no weights were tuned for the dataset; the message says how to tune them.
        """
        name = dataset.name
        path = weights_path(name)
        if not path.exists():
            raise ValueError(f"surface: no tuned weights for dataset {name!r} (looked for {path}); tune them on "
                             f"its training sequences with `packbench tune --dataset {name}`")
        method = cls(SurfaceWeights.read(path), **kwargs)
        method.notes = weights_notes(path, method.weights, dataset, env_config)
        return method

    def weights_identity(self) -> str:
        """A short hash of the weights, recorded in run folders so different weights never mix."""
        return self.weights.identity()

    def score(self, obs: Observation, slot: int, cands: Candidates) -> np.ndarray:
        """The weighted sum of the surface features of every row (lower is better)."""
        f = surface_features(obs.heightmap, obs.items[slot].maps, cands, obs.container, obs.dh, self.weights.reach)
        s = f @ self._w
        return np.where(np.isfinite(s), s, np.inf)
