"""Decision-time inference of the candidate-Q network (issue target: N = 500 in ≤ 5 ms on one core).

Usage::

    python benchmarks/inference.py [--valid 50,150,500] [--repeats 200]

Random weights and inputs of the default shapes (32x32 heightmap, 1024 points, N = 500 rows of
which ``valid`` are real), batch 1, ``torch.set_num_threads(1)``, inference mode.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--valid", default="50,150,500")
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    import torch

    from packbench.learned.networks import CandidateQNet, NetConfig

    torch.set_num_threads(1)
    cfg = NetConfig()
    net = CandidateQNet(cfg).eval()
    g = torch.Generator().manual_seed(0)
    nx, ny = cfg.container.grid_shape(cfg.dh)
    print(f"{'valid':>6s} {'median ms':>10s} {'p90 ms':>8s}   "
          f"(N={cfg.n_candidates}, points={cfg.n_points}, batch 1, 1 thread)")
    for n_valid in (int(v) for v in args.valid.split(",")):
        hmap = torch.rand((1, nx, ny), generator=g) * 0.3
        pts = torch.rand((1, cfg.n_points, 3), generator=g) * 0.1
        cand = torch.rand((1, cfg.n_candidates, 4), generator=g) * 0.3
        mask = torch.zeros((1, cfg.n_candidates), dtype=torch.bool)
        mask[0, :n_valid] = True
        times = []
        with torch.inference_mode():
            for k in range(args.repeats + 10):
                t0 = time.perf_counter()
                net(hmap, pts, cand, mask)
                if k >= 10:
                    times.append(time.perf_counter() - t0)
        print(f"{n_valid:6d} {1e3 * np.median(times):10.2f} {1e3 * np.percentile(times, 90):8.2f}")


if __name__ == "__main__":
    main()
