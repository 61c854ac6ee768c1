"""A known-optimum dataset's instances replayed in the certificate's order, to measure what order costs.

    python benchmarks/cut_order.py DATASET OUT.jsonl
    packbench eval --dataset DATASET --sequences OUT.jsonl --method blbf ...

Writes one sequence per instance of ``DATASET`` (a prepared ``cut`` level): the same items, poses
and yaws as its ``instances.jsonl``, in the order in which a top-down builder would rebuild the
certificate: by the height of each piece's lowest point in the solution, then by its centre's
``y`` and ``x`` (bottom layer first, back-left first). An evaluation of that file scores utility
only (eval gives gaps on the dataset's own instances); `benchmarks/paired_runs.py` pairs it with
the shuffled instances by ``sequence_id``, which both keep. With ``cut.arrival: cut`` the two
differ only in the arrival order.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def certificate_order(ds) -> list:
    """The instances of ``ds`` with their items sorted into the certificate's bottom-up order."""
    from packbench.build.certificate import load_certificates
    from packbench.types import ItemSequence

    seqs, _, certs = load_certificates(ds)
    out = []
    for s in seqs:
        key = {}
        for piece in certs[s.sequence_id]["pieces"]:
            v = ds.load_mesh(piece["object"])[0]
            T = np.asarray(piece["transform"])
            w = v @ T[:3, :3].T + T[:3, 3]
            c = w.mean(axis=0)
            key[piece["object"]] = (round(float(w[:, 2].min()), 4), float(c[1]), float(c[0]))
        items = tuple(sorted(s.items, key=lambda it: key[it.object]))
        out.append(ItemSequence(items, seed=s.seed, sequence_id=s.sequence_id, dataset=s.dataset))
    return out


def main() -> None:
    from packbench.datasets.sequences import sequence_header, write_sequences
    from packbench.datasets.store import load_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="prepared cut dataset (name or folder)")
    ap.add_argument("out", type=Path, help="sequence file to write")
    args = ap.parse_args()
    ds = load_dataset(args.dataset)
    seqs = certificate_order(ds)
    sha = write_sequences(args.out, seqs, sequence_header(ds, "cut-instances-certificate-order", seqs[0].seed, "test"))
    print(f"{args.out}: {len(seqs)} instances in the certificate's order (sha256 {sha[:16]})")


if __name__ == "__main__":
    main()
