"""Known-optimum instances of a prepared ``cut`` dataset: sequences, certificates and their physics check.

After the pipeline has prepared the pieces (:func:`packbench.build.cut.cut_shapes`), each
instance becomes:

* one test sequence in ``instances.jsonl`` (the format of :mod:`packbench.datasets.sequences`):
  its pieces shuffled, each with a uniform yaw and, with ``cut.arrival: stable`` (the default),
  in a kept stable pose drawn uniformly, as the uniform emitter draws them, except that only
  poses in which the piece fits into the bin at some yaw are drawn (see :func:`_fitting_poses`);
  with ``cut.arrival: cut``, in the orientation it was cut in (its ``source_orientation`` pose:
  at rotation 0 every piece can take its certificate orientation, and only the candidate grid
  stands between a method and the certificate's positions); sequence ``k`` uses
  ``sequence_rng(seed, instance, "test")``;
* its certificate in ``certificates.json``: the solid's volume, the pieces' volume (the solid's
  less the gaps, :mod:`packbench.build.cut`), ``u* = pieces' volume / bin volume`` and the pose
  (4x4, mesh frame -> bin frame) of every piece in the solution, i.e. the place it was cut from.

The check replays each certificate in :class:`~packbench.env.sim.PackingSim` with full physics:
pieces are put at their certificate poses one by one, lowest first, and the scene is settled
after each. The certificate survives when every piece ends within ``cut.replay_drift_m`` (centre
of mass) and ``cut.replay_rotation_rad`` of its pose and inside the bin (the environment's
``bounds_tol_m``). Instances whose certificate does not survive, or that lost a piece in the
pipeline, are not emitted; the file lists them under ``dropped`` with the reason.

The certificate is a static arrangement: it shows that ``u*`` is attained by a resting
packing of exactly these pieces (no packing of them exceeds it). It does not claim that a
top-down gripper could build it in the sequence's order, nor (with ``cut.arrival: stable``)
that the arrival poses are the certificate's orientations.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from packbench import _libm as libm
from packbench._io import atomic_write_json
from packbench.types import drawable_poses

__all__ = ["INSTANCES_FILE", "CERTIFICATES_FILE", "CertificateError", "InstanceReport", "ReplayResult",
           "build_instances", "replay_certificate", "load_certificates", "has_certificates", "is_cut_dataset"]

INSTANCES_FILE = "instances.jsonl"
CERTIFICATES_FILE = "certificates.json"
_FORMAT = "packbench-certificates"
_VERSION = 1
#: how closely a prepared piece must match the piece that was cut (AABB sides, metres; volume, relative)
_MATCH_TOL_M, _MATCH_TOL_VOL = 1e-6, 1e-6


class CertificateError(ValueError):
    """A certificates file is missing, malformed, or belongs to another build of the dataset."""


@dataclass
class InstanceReport:
    """What :func:`build_instances` emitted: counts and the dropped instances with reasons."""

    n_cut: int = 0
    n_emitted: int = 0
    dropped: list[dict] = field(default_factory=list)


@dataclass(frozen=True)
class ReplayResult:
    """A certificate replayed in the simulator.

    Attributes:
        ok: every piece stayed within the tolerances and inside the bin.
        max_drift_m: largest centre-of-mass displacement from its certificate pose, metres.
        max_rotation_rad: largest rotation away from its certificate pose, radians.
        n_out: pieces outside the bin (beyond ``bounds_tol_m``).
        utility: volume of the pieces inside the bin / bin volume.
        reason: why not ``ok`` ("" when ok).
    """

    ok: bool
    max_drift_m: float
    max_rotation_rad: float
    n_out: int
    utility: float
    reason: str = ""


def has_certificates(ds) -> bool:
    """Whether the prepared dataset ``ds`` holds known-optimum instances (a certificates file)."""
    return (Path(ds.root) / CERTIFICATES_FILE).is_file()


def is_cut_dataset(ds) -> bool:
    """Whether ``ds`` was built from cut pieces (a ``cut.*`` source in its manifest)."""
    return any(str(src.get("generator", "")).startswith("cut.") for src in ds.manifest.get("sources", []))


def _rotation_angle(r: np.ndarray) -> float:
    return math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def replay_certificate(ds, pieces: list[dict], sim_cfg, bounds_tol_m: float, drift_m: float,
                       rotation_rad: float) -> ReplayResult:
    """Put each piece at its certificate pose (lowest first), settle after each, and compare.

    Args:
        ds: the prepared dataset (parts, volumes, container).
        pieces: ``[{"object": name, "transform": 4x4 nested list}, ...]`` (mesh frame -> bin frame).
        sim_cfg: :class:`~packbench.config.SimConfig`; its ``mode`` must be ``full``.
        bounds_tol_m: the container tolerance (``EnvConfig.bounds_tol_m``).
        drift_m: how far a piece's centre of mass may end from its pose, metres.
        rotation_rad: how far a piece may end turned from its pose, radians.

    Raises:
        ValueError: ``sim_cfg.mode`` is not ``full`` (the check is the test protocol's physics).
    """
    from packbench.env.sim import PackingSim

    if sim_cfg.mode != "full":
        raise ValueError(f"certificate replay needs full physics, got sim mode {sim_cfg.mode!r}")
    sim_cfg = dataclasses.replace(sim_cfg, sleep=False)  # every piece is simulated throughout
    poses = [np.asarray(p["transform"], np.float64) for p in pieces]
    low = [float((ds.load_mesh(p["object"])[0] @ T[:3, :3].T + T[:3, 3])[:, 2].min()) for p, T in zip(pieces, poses)]
    order = sorted(range(len(pieces)), key=lambda k: (low[k], k))
    with PackingSim(ds.container, sim_cfg) as sim:
        bodies = {}
        for k in order:
            name = pieces[k]["object"]
            body = sim.add_object(ds.load_parts(name), ds.object(name).volume, poses[k], name, clearance_m=0.0)
            bodies[body] = k
            res = sim.settle(body)
            if res.unstable:
                return ReplayResult(False, float("nan"), float("nan"), 0, 0.0, f"simulation unstable ({res.reason})")
        states = {s.body: s.transform for s in sim.object_states()}
        drift = max(float(np.linalg.norm(states[b][:3, 3] - poses[k][:3, 3])) for b, k in bodies.items())
        turn = max(_rotation_angle(states[b][:3, :3] @ poses[k][:3, :3].T) for b, k in bodies.items())
        out = set(sim.out_of_bounds(tol=bounds_tol_m))
    inside = sum(ds.object(pieces[k]["object"]).volume for b, k in bodies.items() if b not in out)
    utility = inside / ds.container.volume
    reasons = []
    if out:
        reasons.append(f"{len(out)} piece(s) outside the bin")
    if drift > drift_m:
        reasons.append(f"a piece moved {drift * 1e3:.1f} mm > {drift_m * 1e3:g} mm")
    if turn > rotation_rad:
        reasons.append(f"a piece turned {turn:.3f} rad > {rotation_rad:g} rad")
    return ReplayResult(not reasons, drift, turn, len(out), utility, "; ".join(reasons))


def _placement(ds, name: str, params: dict) -> np.ndarray | str:
    """The certificate pose of one prepared piece, or why it does not match the cut piece.

    The pipeline moves a piece's mesh frame to its centre of mass and keeps its orientation and
    scale (the ``cut`` recipe sets no rescaling), so the pose is a pure translation: the cut
    AABB's corner minus the prepared one's.
    """
    v = ds.load_mesh(name)[0]
    lo, hi = np.asarray(params["aabb_min_m"]), np.asarray(params["aabb_max_m"])
    if np.abs((v.max(axis=0) - v.min(axis=0)) - (hi - lo)).max() > _MATCH_TOL_M:
        return f"{name}: the prepared mesh's extents differ from the cut piece's (it was altered in the pipeline)"
    vol = ds.object(name).volume
    if abs(vol - float(params["volume_m3"])) > _MATCH_TOL_VOL * float(params["volume_m3"]):
        return f"{name}: prepared volume {vol:.6g} m^3 differs from the cut piece's {params['volume_m3']:.6g} m^3"
    T = np.eye(4)
    T[:3, 3] = lo - v.min(axis=0)
    return T


def _fitting_poses(ds, name: str, tol_m: float, n_yaw: int = 72) -> list[int]:
    """Indices of the stable poses of ``name`` in which it can enter the bin at some yaw.

    A pose fits when its resting height is at most Sz and, at one of ``n_yaw`` yaws, its
    footprint's AABB fits Sx x Sy (each within ``tol_m``). A piece arriving in a pose that fits
    at no yaw could not be packed by any method, which would make the instance unsolvable by
    construction rather than hard.
    """
    v = ds.load_mesh(name)[0]
    c = ds.container
    angles = np.linspace(0.0, np.pi, n_yaw, endpoint=False)  # the AABB repeats after a half turn
    rot = np.stack([libm.cos(angles), libm.sin(angles)], axis=1)
    poses = ds.object(name).poses
    out = []
    for k in drawable_poses(poses):  # the stable ones: a source-orientation pose is no stable arrival
        w = v @ np.asarray(poses[k].transform)[:3, :3].T
        if float(np.ptp(w[:, 2])) > c.sz + tol_m:
            continue
        x = w[:, :2] @ rot.T  # (n, yaw): coordinate along each yawed x axis
        y = w[:, :2] @ np.stack([-rot[:, 1], rot[:, 0]], axis=1).T
        if np.any((np.ptp(x, axis=0) <= c.sx + tol_m) & (np.ptp(y, axis=0) <= c.sy + tol_m)):
            out.append(k)
    return out


def _arrival_poses(ds, name: str, arrival: str, tol_m: float) -> list[int] | str:
    """The poses an instance may draw for piece ``name`` (``cut.arrival``), or why there is none."""
    if arrival == "cut":
        out = [k for k, p in enumerate(ds.object(name).poses) if p.source_orientation]
        return out or f"{name}: no cut-orientation pose (the dataset was not prepared with cut.arrival: cut)"
    return _fitting_poses(ds, name, tol_m) or f"{name}: none of its stable poses fits into the bin at any yaw"


def _instance(ds, i: int, names: list[str], cfg, env_cfg, seed: int):
    """``(sequence, certificate)`` of instance ``i``, or ``(None, reason)``."""
    from packbench.datasets.sequences import _yaw, sequence_rng
    from packbench.types import Item, ItemSequence

    pieces = []
    for name in names:
        T = _placement(ds, name, ds.object(name).source["params"])
        if isinstance(T, str):
            return None, T
        pieces.append({"object": name, "transform": T.tolist()})
    solid = float(np.prod(ds.object(names[0]).source["params"]["solid_m"]))
    cut = sum(float(ds.object(n).source["params"]["cut_volume_m3"]) for n in names)
    if abs(cut - solid) > _MATCH_TOL_VOL * solid:
        return None, f"the pieces as cut sum to {cut:.6g} m^3, not the solid's {solid:.6g} m^3"
    volume = sum(ds.object(n).volume for n in names)  # the pieces as packed (shrunk by the gap)
    rep = replay_certificate(ds, pieces, env_cfg.sim, env_cfg.bounds_tol_m, cfg.cut.replay_drift_m,
                             cfg.cut.replay_rotation_rad)
    if not rep.ok:
        return None, f"certificate did not survive physics: {rep.reason}"
    fitting = {}
    for name in names:
        fitting[name] = _arrival_poses(ds, name, cfg.cut.arrival, env_cfg.bounds_tol_m)
        if isinstance(fitting[name], str):
            return None, fitting[name]
    rng = sequence_rng(seed, i, "test")
    items = tuple(Item(names[k], fitting[names[k]][int(rng.integers(len(fitting[names[k]])))], _yaw(rng))
                  for k in rng.permutation(len(names)))
    cert = {"instance": i, "solid_volume_m3": solid, "pieces_volume_m3": volume,
            "u_star": volume / ds.container.volume, "pieces": pieces,
            "replay": {"max_drift_m": rep.max_drift_m, "max_rotation_rad": rep.max_rotation_rad,
                       "utility": rep.utility}}
    return ItemSequence(items, seed=int(seed), dataset=ds.name), cert


def build_instances(root: str | Path, cfg, log: Callable[[str], None] | None = None) -> InstanceReport:
    """Write ``instances.jsonl`` and ``certificates.json`` for the prepared ``cut`` dataset in ``root``.

    Args:
        root: the dataset folder (its manifest already written by the prepare run).
        cfg: the :class:`~packbench.config.PrepareConfig` that built it (``cut``, ``seed``).
        log: receives one line per dropped instance (default: nothing).

    Returns:
        an :class:`InstanceReport`.

    Raises:
        CertificateError: no instance survived (nothing would be written).
    """
    from packbench.config import to_dict
    from packbench.datasets.sequences import sequence_header, write_sequences
    from packbench.datasets.store import load_dataset
    from packbench.env.factory import env_config_for
    from packbench.types import ItemSequence

    root = Path(root)
    ds = load_dataset(root)
    env_cfg = env_config_for(ds, {"sim": {"mode": "full"}})
    by_instance: dict[int, dict[int, str]] = {}
    expected: dict[int, int] = {}
    for o in ds.objects:
        p = o.source.get("params", {})
        by_instance.setdefault(int(p["instance"]), {})[int(p["piece"])] = o.name
        expected[int(p["instance"])] = int(p["n_pieces"])
    for r in ds.manifest.get("rejected", []):  # an instance that lost a piece in the pipeline
        p = (r.get("source") or {}).get("params", {})
        if "instance" in p:
            expected[int(p["instance"])] = int(p["n_pieces"])
    report, seqs, certs = InstanceReport(n_cut=len(expected)), [], []
    for i in sorted(expected):
        have = by_instance.get(i, {})
        if len(have) != expected[i]:
            lost = [r["name"] for r in ds.manifest.get("rejected", []) if
                    (r.get("source") or {}).get("params", {}).get("instance") == i]
            seq, info = None, f"{expected[i] - len(have)} piece(s) rejected by the pipeline ({', '.join(lost)})"
        else:
            seq, info = _instance(ds, i, [have[k] for k in sorted(have)], cfg, env_cfg, cfg.seed)
        if seq is None:
            report.dropped.append({"instance": i, "reason": info})
            if log:
                log(f"dropped instance {i}: {info}")
            continue
        seqs.append(ItemSequence(seq.items, seed=seq.seed, sequence_id=len(seqs), dataset=seq.dataset))
        certs.append({"sequence_id": len(certs), **info})
    report.n_emitted = len(seqs)
    if not seqs:
        raise CertificateError(f"{root}: no instance survived ({len(report.dropped)} dropped: "
                               + "; ".join(d["reason"] for d in report.dropped[:3]) + ")")
    header = {**sequence_header(ds, "cut-instances", cfg.seed, "test"), "certificates": CERTIFICATES_FILE}
    sha = write_sequences(root / INSTANCES_FILE, seqs, header)
    atomic_write_json(root / CERTIFICATES_FILE, {
        "format": _FORMAT, "version": _VERSION, "dataset": ds.name, "dataset_content_hash": ds.content_hash,
        "instances_file": INSTANCES_FILE, "sequences_sha256": sha, "container_m": list(ds.container.size),
        "bin_volume_m3": ds.container.volume, "cut": to_dict(cfg.cut), "env": {
            "bounds_tol_m": env_cfg.bounds_tol_m, "sim": to_dict(env_cfg.sim)},
        "n_cut": report.n_cut, "n_emitted": report.n_emitted, "dropped": report.dropped, "instances": certs})
    return report


def load_certificates(ds) -> tuple[list, str, dict[int, dict]]:
    """The known-optimum instances of ``ds``: ``(sequences, sha256, {sequence_id: certificate})``.

    Raises:
        CertificateError: naming the file, when it is missing, of another format or version, made
            from another build of the dataset, or does not match the instances file.
    """
    from packbench.datasets.sequences import SequenceFileError, read_sequences_for

    path = Path(ds.root) / CERTIFICATES_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CertificateError(f"{path}: missing; this dataset holds no known-optimum instances") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise CertificateError(f"{path}: cannot read ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != _FORMAT or data.get("version") != _VERSION:
        raise CertificateError(f"{path}: not a {_FORMAT} file of version {_VERSION}")
    if data.get("dataset_content_hash") != ds.content_hash:
        raise CertificateError(f"{path}: made from a build of content hash {data.get('dataset_content_hash')}, but "
                               f"{ds.root} has {ds.content_hash}; prepare the dataset again")
    try:
        seqs, sha, _ = read_sequences_for(Path(ds.root) / data.get("instances_file", INSTANCES_FILE), ds)
    except SequenceFileError as exc:
        raise CertificateError(str(exc)) from None
    if sha != data.get("sequences_sha256"):
        raise CertificateError(f"{path}: its sequences_sha256 does not match {INSTANCES_FILE}; "
                               "prepare the dataset again")
    certs = {int(c["sequence_id"]): c for c in data["instances"]}
    if sorted(certs) != [s.sequence_id for s in seqs]:
        raise CertificateError(f"{path}: its instances do not match the sequences of {INSTANCES_FILE}")
    return seqs, sha, certs
