"""A deep check of a prepared dataset build (``packbench datasets verify``).

:func:`~packbench.datasets.store.load_dataset` stops at the first manifest entry or file that
differs from what prepare recorded. :func:`verify_dataset` goes through the whole build and
reports every problem it finds, including ones a digest cannot see (a build written by a buggy
or edited packbench): each mesh, parts and points file must parse with sane shapes and finite
values, every pose transform must be a rigid motion that rests the mesh in its canonical frame,
and each recorded volume must be positive and match the volume of its mesh file.

Tolerances are far above what the file formats' rounding causes (OBJ coordinates have 9
significant digits, transforms 12 decimals) and far below any error that changes an episode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from packbench.datasets.store import (
    FILE_ROLES,
    DatasetError,
    file_digests,
    manifest_content_hash,
    read_manifest,
    rebuild_hint,
    resolve_dataset_path,
)

__all__ = ["verify_dataset", "VOLUME_RTOL", "LENGTH_ATOL_M", "ROTATION_ATOL", "PROBABILITY_ATOL"]

#: relative tolerance between ``volume_m3`` and the volume enclosed by the mesh file
VOLUME_RTOL = 1e-4
#: metres; extents, centre of mass at the origin, canonical frame (FLB corner at the origin)
LENGTH_ATOL_M = 1e-5
#: max |RᵀR − I| and |det R − 1| of a pose rotation (computed poses deviate by up to ~1e-6)
ROTATION_ATOL = 1e-4
#: |Σ probability − 1| of an object's kept poses
PROBABILITY_ATOL = 1e-6


def verify_dataset(name_or_path: str | Path) -> tuple[Path, list[str], int]:
    """Check a whole prepared build and list every problem found.

    Args:
        name_or_path: a dataset folder, or a dataset name under the data root.

    Returns:
        ``(dataset folder, problems, number of objects checked)``; each problem is one line
        that starts with the file it concerns. An empty list means the build is clean.
    """
    root = resolve_dataset_path(name_or_path)
    try:
        mpath, manifest, _ = read_manifest(root, name_or_path)
    except DatasetError as exc:
        return root, [str(exc)], 0
    problems: list[str] = []
    entries = manifest["objects"]
    recorded = "content_hash" in manifest and all(isinstance(e.get("files_sha256"), dict) for e in entries)
    if not recorded:
        problems.append(f"{mpath}: records no file digests (a build from an older packbench); re-run "
                        f"{rebuild_hint(root, manifest)} to record them")
    else:
        try:
            now = manifest_content_hash(manifest)
        except (KeyError, TypeError, ValueError) as exc:
            now = f"uncomputable ({exc!r})"
        if now != manifest["content_hash"]:
            problems.append(f"{mpath}: its entries no longer match the content hash recorded by prepare "
                            f"({manifest['content_hash']}, now {now})")
    names = [e["name"] for e in entries]
    for dup in sorted({n for n in names if names.count(n) > 1}):
        problems.append(f"{mpath}: object name {dup!r} occurs {names.count(dup)} times")
    for e in entries:
        problems.extend(_check_object(root, mpath, e, manifest, recorded))
    return root, problems, len(entries)


def _check_object(root: Path, mpath: Path, e: dict, manifest: dict, recorded: bool) -> list[str]:
    name = e["name"]
    out: list[str] = []
    paths = {role: root / e[role] for role in FILE_ROLES}
    for role, path in paths.items():
        if not path.resolve().is_relative_to(root.resolve()):
            out.append(f"{mpath}: object {name!r}: its {role} file {e[role]} lies outside the dataset folder")
        elif not path.is_file():
            out.append(f"{path}: missing (the {role} file of object {name!r})")
    if out:
        return out
    if recorded:
        now = file_digests(root, e)
        for role in FILE_ROLES:
            if now[role] != e["files_sha256"].get(role):
                out.append(f"{paths[role]}: its SHA-256 differs from the one {mpath.name} recorded "
                           f"(changed after prepare)")

    volume = float(e["volume_m3"])
    if not (np.isfinite(volume) and volume > 0):
        out.append(f"{mpath}: object {name!r}: volume_m3 {volume!r} is not a positive number")
    mesh = _check_mesh(paths["mesh"], name, e, volume, out)
    _check_parts(paths["parts"], e, out)
    _check_points(paths["points"], mesh, manifest, out)
    _check_poses(mpath, name, e["poses"], mesh, out)
    return out


def _check_triangles(path: Path, what: str, v: np.ndarray, f: np.ndarray, out: list[str]) -> bool:
    """Shapes, finiteness and indices of one triangle mesh; False (with a problem) if unusable."""
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or f.ndim != 2 or f.shape[1] != 3 or len(f) < 4:
        out.append(f"{path}: {what} has {len(v)} vertices and {len(f)} faces (a closed solid needs 4 of each)")
        return False
    if not np.isfinite(v).all():
        out.append(f"{path}: {what} has non-finite vertex coordinates")
        return False
    if f.min() < 0 or f.max() >= len(v):
        out.append(f"{path}: {what} has faces indexing missing vertices")
        return False
    return True


def _read_obj(path: Path, reader, out: list[str]):
    try:
        return reader(path)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        msg = (str(exc).splitlines() or [""])[0]
        out.append(msg if msg.startswith(str(path)) else
                   f"{path}: does not parse as OBJ (truncated or malformed: {type(exc).__name__}: {msg[:100]})")
        return None


def _check_mesh(path: Path, name: str, e: dict, volume: float, out: list[str]):
    """Check the visual mesh; ``(vertices, faces)``, or None when unusable.

    It must parse and be a closed outward solid whose volume, extents and centre of mass match
    the entry.
    """
    from packbench.datasets.hulls import signed_volume
    from packbench.datasets.meshio import read_mesh_obj

    mesh = _read_obj(path, read_mesh_obj, out)
    if mesh is None or not _check_triangles(path, "the mesh", *mesh, out):
        return None
    v, f = mesh
    tri = v[f]
    dets = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    vol = signed_volume(v, f)
    if not vol > 0:
        out.append(f"{path}: the mesh encloses no positive volume ({vol:.3g} m^3: open or inward-facing)")
        return None
    if np.isfinite(volume) and volume > 0 and abs(volume - vol) > VOLUME_RTOL * vol:
        out.append(f"{path}: the mesh encloses {vol:.6g} m^3 but the manifest's volume_m3 of {name!r} is "
                   f"{volume:.6g} (relative tolerance {VOLUME_RTOL:g})")
    ext = np.ptp(v, axis=0)
    try:
        recorded = np.asarray(e["extents_m"], dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        out.append(f"{path}: the manifest's extents_m of {name!r} is not 3 numbers")
    else:
        if not np.allclose(ext, recorded, rtol=0, atol=LENGTH_ATOL_M):
            out.append(f"{path}: the mesh spans {np.round(ext, 6).tolist()} m but extents_m of {name!r} is "
                       f"{recorded.tolist()}")
    com = (dets[:, None] * tri.sum(axis=1)).sum(axis=0) / (4.0 * dets.sum())  # tetrahedra from the origin
    if np.abs(com).max() > LENGTH_ATOL_M:
        out.append(f"{path}: the mesh's centre of mass is at {np.round(com, 6).tolist()} m, not at the origin "
                   f"of its object frame")
    return v, f


def _check_parts(path: Path, e: dict, out: list[str]) -> None:
    from packbench.datasets.hulls import signed_volume
    from packbench.datasets.meshio import read_parts_obj

    parts = _read_obj(path, read_parts_obj, out)
    if parts is None:
        return
    if len(parts) != e["n_hulls"]:
        out.append(f"{path}: holds {len(parts)} parts but the manifest's n_hulls of {e['name']!r} is {e['n_hulls']}")
    for k, (v, f) in enumerate(parts):
        if _check_triangles(path, f"part {k}", v, f, out) and not signed_volume(v, f) > 0:
            out.append(f"{path}: part {k} encloses no positive volume (open or inward-facing)")


def _check_points(path: Path, mesh, manifest: dict, out: list[str]) -> None:
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("points", "normals") if k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        out.append(f"{path}: does not load as NPZ ({exc})")
        return
    if set(arrays) != {"points", "normals"}:
        out.append(f"{path}: lacks {', '.join(sorted({'points', 'normals'} - set(arrays)))}")
        return
    p, n = arrays["points"], arrays["normals"]
    if p.ndim != 2 or p.shape[1:] != (3,) or n.shape != p.shape or len(p) == 0:
        out.append(f"{path}: points {p.shape} and normals {n.shape} are not the same (n, 3) with n > 0")
        return
    want = (manifest.get("config") or {}).get("n_points")
    if want is not None and len(p) != want:
        out.append(f"{path}: {len(p)} points but the config's n_points is {want}")
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        out.append(f"{path}: non-finite points or normals")
        return
    if np.abs(np.linalg.norm(n, axis=1) - 1.0).max() > 1e-3:
        out.append(f"{path}: normals are not unit vectors")
    if mesh is not None:
        lo, hi = mesh[0].min(axis=0) - LENGTH_ATOL_M, mesh[0].max(axis=0) + LENGTH_ATOL_M
        if ((p < lo) | (p > hi)).any():
            out.append(f"{path}: points lie outside the mesh's bounding box")


def _check_poses(mpath: Path, name: str, poses: list, mesh, out: list[str]) -> None:
    total = 0.0
    for k, pose in enumerate(poses):
        where = f"{mpath}: object {name!r} pose {k}"
        try:
            t = np.asarray(pose["transform"], dtype=np.float64)
            prob = float(pose["probability"])
        except (KeyError, TypeError, ValueError):
            out.append(f"{where}: malformed (needs a 4x4 transform and a probability)")
            continue
        if pose.get("source_orientation") is True:  # an arrival the emitters never draw: probability 0
            if prob != 0.0:
                out.append(f"{where}: a source-orientation pose has probability {prob!r}, not 0")
        elif not (np.isfinite(prob) and 0.0 < prob <= 1.0):
            out.append(f"{where}: probability {prob!r} is not in (0, 1]")
        else:
            total += prob
        if t.shape != (4, 4) or not np.isfinite(t).all():
            out.append(f"{where}: transform is not a finite 4x4 matrix")
            continue
        r = t[:3, :3]
        err = max(float(np.abs(r.T @ r - np.eye(3)).max()), abs(float(np.linalg.det(r)) - 1.0))
        if err > ROTATION_ATOL or not np.array_equal(t[3], [0.0, 0.0, 0.0, 1.0]):
            out.append(f"{where}: transform is not a rigid motion (rotation error {err:.2g}, last row "
                       f"{t[3].tolist()})")
            continue
        if mesh is not None:
            low = (mesh[0] @ r.T + t[:3, 3]).min(axis=0)
            if np.abs(low).max() > LENGTH_ATOL_M:
                out.append(f"{where}: the posed mesh's lowest corner is at {np.round(low, 6).tolist()} m, not at "
                           f"the origin (canonical resting frame)")
    if poses and abs(total - 1.0) > PROBABILITY_ATOL:
        out.append(f"{mpath}: object {name!r}: kept pose probabilities sum to {total:.9g}, not 1")
