"""Learning from demonstrations (DQfD, Hester et al. 2018) for the placement policy.

The large-margin loss over candidate Q values and the test for rows that repeat the expert's
placement.

A heuristic teacher (``TrainConfig.teacher``, an ``*-candidates`` method) plays the first
``demo_steps`` steps of a run; its choices fill a permanent demonstration buffer on which
:func:`margin_loss` keeps the expert's Q ahead of every other valid candidate by a margin. The
term is part of the learner's one loss per update
(:class:`~packbench.learned.rainbow.DemoLoss`, weight ``demo_weight``, every ``margin_every``-th
update), as in DQfD's combined loss.
"""

from __future__ import annotations

__all__ = ["margin_loss", "equivalent_rows", "same_placement", "same_cloud", "make_teacher"]


def margin_loss(q, mask, expert, margin: float, same=None):
    """DQfD large-margin loss, mean over the batch.

    Args:
        q: (B, N) Q values, ``-inf`` on masked rows.
        mask: (B, N) bool valid rows.
        expert: (B,) int64 demonstrated rows (valid).
        margin: the margin m, in return units.
        same: optional (B, N) bool, rows that place the object exactly like the expert's row
            (see :func:`equivalent_rows`); they are left out of the max, because no Q can
            (or should) separate two identical placements.

    Returns:
        Scalar ``mean_b( max(q_E, max_{a not same} q_a + m) - q_E )`` (>= 0; 0 once the
        expert's Q leads every other valid placement by m).
    """
    import torch

    rows = torch.arange(q.shape[0], device=q.device)
    others = mask.clone()
    if same is not None:
        others &= ~same
    others[rows, expert] = False
    q_e = q[rows, expert]
    rival = torch.where(others, q + float(margin), torch.full_like(q, float("-inf"))).max(dim=1).values
    return (torch.maximum(rival, q_e) - q_e).mean()


def equivalent_rows(candidates, mask, points, expert, tol: float = 1e-3):
    """(B, N) bool: valid rows whose placement equals the expert row's up to symmetry.

    Two rows are taken as the same placement when their FLB corner ``(lx, ly, lz)`` and their
    rotated AABB footprint agree within ``tol`` metres — e.g. θ and θ + π of a centrally
    symmetric piece. (θ vs θ + π of an L-shape also match and are thereby only spared the
    margin, not confused: the TD loss still tells them apart.)

    Args:
        candidates: (B, N, 4) rows (θ, lx, ly, lz).
        mask: (B, N) bool valid rows.
        points: (B, P, 3) canonical clouds (their extents give the footprint).
        expert: (B,) int64 demonstrated rows.
        tol: agreement tolerance, metres.
    """
    import torch

    ext = points.amax(dim=1) - points.amin(dim=1)
    theta = candidates[..., 0]
    c, s = torch.cos(theta).abs(), torch.sin(theta).abs()
    wx = c * ext[:, :1] + s * ext[:, 1:2]
    wy = s * ext[:, :1] + c * ext[:, 1:2]
    key = torch.stack([candidates[..., 1], candidates[..., 2], candidates[..., 3], wx, wy], dim=-1)
    rows = torch.arange(candidates.shape[0], device=candidates.device)
    ref = key[rows, expert].unsqueeze(1)
    return mask & ((key - ref).abs() < tol).all(dim=-1)


def same_placement(inputs, expert):
    """:func:`equivalent_rows` on the placement network's inputs ``(heightmap, points, candidates, mask)``.

    The ``same`` hook of the placement network's :class:`~packbench.learned.rainbow.DemoLoss`.

    Args:
        inputs: tensors heightmap (B, nx, ny), points (B, P, 3), candidates (B, N, 4), mask (B, N).
        expert: (B,) int64 demonstrated rows.

    Returns:
        (B, N) bool, as :func:`equivalent_rows`.
    """
    _, points, candidates, mask = inputs
    return equivalent_rows(candidates, mask, points, expert)


def same_cloud(inputs, expert):
    """Buffer slots that hold the very cloud of the expert's slot: the ordering network's ``same`` hook.

    Picking either of two identical objects (same object and pose, so the replay gives them the
    same cloud) is the same decision, so the margin does not separate them.

    Args:
        inputs: tensors heightmap (B, nx, ny), points (B, K, P, 3), mask (B, K).
        expert: (B,) int64 demonstrated slots.

    Returns:
        (B, K) bool, True at the expert's slot and at every slot with an identical cloud.
    """
    import torch

    _, points, _ = inputs
    picked = points[torch.arange(points.shape[0], device=points.device), expert]  # (B, P, 3)
    return (points == picked[:, None]).flatten(2).all(dim=2)


def make_teacher(name: str, dataset, order: str | None = None):
    """The demonstrating heuristic ``name`` on ``dataset``, with buffer ordering ``order``.

    The one place a run's teacher is built (the actors' environments and the validation of the
    teacher use it), so the teacher that is validated is the one that demonstrates.

    Args:
        name: a registered method id scoring the candidates (``*-candidates``).
        dataset: the :class:`~packbench.datasets.store.PreparedDataset`.
        order: ``lfss`` / ``random`` / ``joint`` (None = the method's joint scoring).

    Raises:
        ValueError: the method does not score the candidates, or takes no buffer ordering.
    """
    from packbench.baselines.ordering import make_order
    from packbench.registry import methods

    kwargs = {}
    if order is not None:
        if "order" not in getattr(methods.spec(name).load(), "run_settings", ()):
            raise ValueError(f"teacher {name!r} takes no buffer ordering (teacher_order {order!r})")
        kwargs["order"] = make_order(order)
    teacher = methods.make(name, dataset=dataset, **kwargs)
    if getattr(teacher, "action_set", None) != "candidates":
        raise ValueError(f"teacher {name!r} must score the candidates (action_set 'candidates'), e.g. 'hm-candidates'")
    return teacher
