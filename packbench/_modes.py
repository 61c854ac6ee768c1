"""The physics modes, importable without numpy (the CLI's ``--sim-mode`` choices); see :mod:`packbench.config`."""

from __future__ import annotations

import typing
from typing import Literal

__all__ = ["SimMode", "SIM_MODES"]

#: physics modes: ``full`` is the test protocol; ``partial`` and ``kinematic`` are for training
SimMode = Literal["full", "partial", "kinematic"]
SIM_MODES: tuple[str, ...] = typing.get_args(SimMode)
