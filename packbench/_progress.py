"""One progress bar for long jobs: tqdm on stderr with ETA, or a silent stand-in."""

from __future__ import annotations

import sys

__all__ = ["progress_bar"]


class _NoBar:
    def update(self, n: int = 1) -> None:
        """Nothing to show."""

    def close(self) -> None:
        """Nothing to close."""


def progress_bar(total: int, enabled: bool = True, desc: str = "", unit: str = "it"):
    """A tqdm bar on stderr (never stdout, which may carry --json output)."""
    if not enabled or total == 0:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)
