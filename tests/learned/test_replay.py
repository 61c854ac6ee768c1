"""Sum-tree, prioritised sampling, IS weights, n-step returns, streams, compact storage, the
observation-free core another network's replay reuses, and the training run's memories."""

from dataclasses import dataclass

import numpy as np
import pytest
from scipy import stats

from packbench.learned.replay import Memory, NStepReplay, ReplayBuffer, SumTree, linear_beta, placement_memory

N, MAP = 8, (4, 4)


def _step(value, n_valid=3):
    """An observation whose heightmap is filled with ``value`` (identifies the step)."""
    hmap = np.full(MAP, value, np.float32)
    cand = np.zeros((N, 4), np.float32)
    cand[:n_valid] = value + np.arange(n_valid * 4).reshape(n_valid, 4) * 1e-3
    mask = np.zeros(N, bool)
    mask[:n_valid] = True
    return hmap, np.full((5, 3), value, np.float32), cand, mask


def _buffer(**kw):
    args = dict(n_step=3, gamma=0.5, alpha=1.0, seed=0)
    args.update(kw)
    return ReplayBuffer(args.pop("capacity", 64), MAP, N, 5, **args)


def _add(rb, worker, value, reward, done, n_valid=3):
    hmap, pts, cand, mask = _step(value, n_valid)
    return rb.add(worker, hmap, pts, cand, mask, 0, reward, done)


def _all_transitions(rb):
    """slot -> (return, gamma_n, done, next heightmap value), sampled exhaustively."""
    seen = {}
    for _ in range(200):
        b = rb.sample(16, 0.5)
        for k, s in enumerate(b.indices):
            nxt = None if b.done[k] else float(b.next_heightmap[k, 0, 0])
            seen[int(s)] = (float(b.reward[k]), float(b.gamma_n[k]), bool(b.done[k]), nxt,
                            float(b.heightmap[k, 0, 0]))
    return seen


def test_sum_tree__update_total_and_find_match_a_cumsum_reference():
    rng = np.random.default_rng(0)
    tree = SumTree(13)
    ref = np.zeros(13)
    for _ in range(20):
        idx = rng.integers(0, 13, size=4)
        val = rng.random(4)
        tree.update(idx, val)
        for i, v in zip(idx, val):
            ref[i] = v  # last occurrence wins, as documented
    assert tree.total == pytest.approx(ref.sum())
    np.testing.assert_allclose(tree.get(np.arange(13)), ref)
    mass = rng.random(1000) * ref.sum()
    np.testing.assert_array_equal(tree.find(mass), np.searchsorted(np.cumsum(ref), mass, side="right"))


def test_sum_tree__find_never_returns_a_zero_leaf():
    tree = SumTree(8)
    tree.update([2, 5], [1.0, 3.0])
    got = tree.find(np.array([0.0, 1.0, 1.0 - 1e-15, 4.0 - 1e-12, 3.999999]))
    assert set(got.tolist()) <= {2, 5}
    assert got[0] == 2 and got[1] == 5


def test_replay_buffer__sampling_frequencies_match_priorities():
    rb = _buffer(alpha=0.7, n_step=1)
    for t in range(6):
        _add(rb, 0, t, 1.0, t == 5)
    prio = np.array([0.5, 1.0, 2.0, 4.0, 0.25, 3.0])
    rb.update_priorities(np.arange(6), prio)
    expected = (prio + rb.priority_eps) ** 0.7
    expected /= expected.sum()
    counts = np.zeros(6)
    for _ in range(500):
        b = rb.sample(32, 0.4)
        counts += np.bincount(b.indices, minlength=6)
    _, p_value = stats.chisquare(counts, expected * counts.sum())
    assert p_value > 1e-3, (counts / counts.sum(), expected)


def test_replay_buffer__importance_weights_match_hand_computation():
    rb = _buffer(alpha=1.0, n_step=1, priority_eps=0.0)
    for t in range(4):
        _add(rb, 0, t, 1.0, t == 3)
    rb.update_priorities(np.arange(4), [1.0, 2.0, 3.0, 4.0])
    b = rb.sample(64, beta=0.5)
    p = np.array([1.0, 2.0, 3.0, 4.0]) / 10.0
    w = (4 * p[b.indices]) ** -0.5
    np.testing.assert_allclose(b.weights, w / w.max(), rtol=1e-6)


def test_replay_buffer__new_transitions_get_max_priority():
    rb = _buffer(n_step=1, alpha=1.0, priority_eps=0.0)
    _add(rb, 0, 0, 1.0, False)
    _add(rb, 0, 1, 1.0, False)
    rb.update_priorities([0], [7.0])
    _add(rb, 0, 2, 1.0, True)  # completes slots 1 and 2 at the max priority seen (7)
    np.testing.assert_allclose(rb.tree.get([0, 1, 2]), [7.0, 7.0, 7.0])


def test_replay_buffer__n_step_returns_by_hand_with_episode_end_in_window():
    rb = _buffer(n_step=3, gamma=0.5)
    for t, r in enumerate([1.0, 2.0, 3.0, 4.0, 5.0]):
        _add(rb, 0, t, r, t == 4)
    seen = _all_transitions(rb)
    assert len(rb) == 5 and len(seen) == 5
    assert seen[0] == (1 + 0.5 * 2 + 0.25 * 3, 0.125, False, 3.0, 0.0)
    assert seen[1] == (2 + 0.5 * 3 + 0.25 * 4, 0.125, False, 4.0, 1.0)
    assert seen[2] == (3 + 0.5 * 4 + 0.25 * 5, 0.125, True, None, 2.0)
    assert seen[3] == (4 + 0.5 * 5, 0.25, True, None, 3.0)
    assert seen[4] == (5.0, 0.5, True, None, 4.0)


def test_replay_buffer__worker_streams_are_never_mixed():
    rb = _buffer(n_step=2, gamma=0.5)
    # Interleave two workers; worker 1 ends its episode early and starts a new one.
    plan = [(0, 0, 1.0, False), (1, 10, 10.0, False), (0, 1, 2.0, False), (1, 11, 20.0, True),
            (1, 12, 40.0, False), (0, 2, 4.0, False), (1, 13, 80.0, False), (0, 3, 8.0, True)]
    slot_of = {}
    for w, v, r, d in plan:
        slot_of[v] = _add(rb, w, v, r, d)
    all_seen = _all_transitions(rb)
    seen = {v: all_seen[slot_of[v]] for v in [0, 1, 2, 3, 10, 11]}
    assert seen[0] == (1 + 0.5 * 2, 0.25, False, 2.0, 0.0)
    assert seen[1] == (2 + 0.5 * 4, 0.25, False, 3.0, 1.0)
    assert seen[2] == (4 + 0.5 * 8, 0.25, True, None, 2.0)
    assert seen[3] == (8.0, 0.5, True, None, 3.0)
    assert seen[10] == (10 + 0.5 * 20, 0.25, True, None, 10.0)
    assert seen[11] == (20.0, 0.5, True, None, 11.0)
    # Worker 1's new episode (12, 13) has an open window: not sampleable until step 14.
    assert slot_of[12] not in all_seen and len(rb) == 6
    slot_of[14] = _add(rb, 1, 14, 160.0, False)
    assert _all_transitions(rb)[slot_of[12]] == (40 + 0.5 * 80, 0.25, False, 14.0, 12.0)


def test_replay_buffer__incomplete_windows_are_not_sampled():
    rb = _buffer(n_step=3)
    _add(rb, 0, 0, 1.0, False)
    _add(rb, 0, 1, 1.0, False)
    assert len(rb) == 0
    with pytest.raises(ValueError, match="no completed transition"):
        rb.sample(4, 0.5)


def test_replay_buffer__eviction_keeps_every_sampled_transition_consistent():
    rng = np.random.default_rng(1)
    # Tiny ring and row pool (3 rows per slot on average, up to 8 per step) force both kinds
    # of eviction; every sampled transition must still decode to what was added.
    rb = _buffer(capacity=16, n_step=2, gamma=0.5, rows_per_slot=3)
    truth = {}
    value = 0
    for _ in range(300):
        worker = int(rng.integers(0, 3))
        n_valid = int(rng.integers(1, N + 1))
        value += 1
        _add(rb, worker, value, 1.0, bool(rng.random() < 0.2), n_valid)
        truth[value] = (worker, n_valid)
        if value % 10 == 0 and len(rb):
            b = rb.sample(8, 0.5)
            for k in range(8):
                v = int(round(float(b.heightmap[k, 0, 0])))
                _, ref_cand, ref_mask = _step(v, truth[v][1])[1:]
                np.testing.assert_allclose(b.candidates[k], ref_cand.astype(np.float16), rtol=0)
                np.testing.assert_array_equal(b.mask[k], ref_mask)
                assert b.mask[k, b.action[k]]
                if not b.done[k]:
                    nv = int(round(float(b.next_heightmap[k, 0, 0])))
                    assert truth[nv][0] == truth[v][0] and nv > v  # same worker, later step
                    assert b.next_mask[k].sum() == truth[nv][1]
                else:
                    assert not b.next_mask[k].any()
    assert 0 < len(rb) <= 16


def test_replay_buffer__points_provider_gets_keys():
    calls = []

    def provider(keys):
        calls.append(keys.copy())
        return np.repeat(keys[:, None, :].astype(np.float32), 5, axis=1)

    rb = ReplayBuffer(8, MAP, N, 5, n_step=1, points_provider=provider)
    hmap, _, cand, mask = _step(1.0)
    rb.add(0, hmap, np.array([3, 1, 2]), cand, mask, 0, 1.0, False)
    rb.add(0, hmap, np.array([4, 0, 7]), cand, mask, 1, 1.0, True)
    b = rb.sample(4, 0.5)
    keys = {0: [3, 1, 2], 1: [4, 0, 7]}
    for k, s in enumerate(b.indices):
        np.testing.assert_array_equal(b.points[k, 0], keys[int(s)])
    assert all(c.dtype == np.int64 and c.shape[1] == 3 for c in calls)


def test_replay_buffer__1e5_transitions_fit_in_500_mb():
    rb = ReplayBuffer(100_000, (32, 32), 500, 1024, points_provider=lambda k: None)
    assert rb.nbytes < 500e6, rb.nbytes
    # Without a provider the clouds alone (float16) need 100k * 1024 * 3 * 2 bytes more.
    assert ReplayBuffer(1000, (32, 32), 500, 1024).nbytes == pytest.approx(rb.nbytes / 100 + 1000 * 6144, rel=0.01)


def test_replay_buffer__rejects_an_invalid_action():
    rb = _buffer()
    hmap, pts, cand, mask = _step(0.0)
    with pytest.raises(ValueError, match="not a valid candidate"):
        rb.add(0, hmap, pts, cand, mask, 5, 1.0, False)


def test_replay_buffer__save_load_round_trip_resumes_identically(tmp_path):
    rb = _buffer(capacity=16, n_step=2, rows_per_slot=3)
    rng = np.random.default_rng(2)
    for t in range(40):
        _add(rb, t % 2, t, float(t), rng.random() < 0.2, int(rng.integers(1, N + 1)))
    rb.update_priorities(*(lambda b: (b.indices, rng.random(8)))(rb.sample(8, 0.5)))
    rb.save(tmp_path / "replay.npz")
    rb2 = _buffer(capacity=16, n_step=2, rows_per_slot=3, seed=99)
    rb2.load(tmp_path / "replay.npz")
    for t in range(40, 60):  # continuing both must give identical streams and samples
        for buf in (rb, rb2):
            _add(buf, t % 2, t, float(t), t % 7 == 0, 1 + t % N)
    a, b = rb.sample(8, 0.5), rb2.sample(8, 0.5)
    for field in ("indices", "reward", "heightmap", "candidates", "next_mask", "weights"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    with pytest.raises(ValueError, match="shape"):
        _buffer(capacity=32).load(tmp_path / "replay.npz")


def test_linear_beta__anneals_to_one():
    assert linear_beta(0, 0.4, 100) == pytest.approx(0.4)
    assert linear_beta(50, 0.4, 100) == pytest.approx(0.7)
    assert linear_beta(10**6, 0.4, 100) == 1.0


def test_replay_buffer__file_format_is_unchanged(tmp_path):
    """replay.npz of earlier runs must keep loading: same arrays, same scalar order."""
    rb = ReplayBuffer(8, MAP, N, 5, n_step=2, points_provider=lambda k: np.zeros((len(k), 5, 3), np.float32))
    for t in range(5):
        hmap, _, cand, mask = _step(t)
        rb.add(0, hmap, np.array([1, 0, 0]), cand, mask, 0, 1.0, t == 4)
    with np.load(rb.save(tmp_path / "replay.npz")) as data:
        assert set(data.files) == {
            "heightmap", "keys", "rows", "row_mask", "row_start", "row_count", "action", "step_reward", "ret",
            "gamma_n", "done", "next_slot", "live", "ready", "pending_owner", "tree", "scalars", "rng_state"}
        assert data["scalars"].tolist() == [rb.max_priority, rb.pos, rb.row_head, rb.n_ready, rb.steps_added]
    assert NStepReplay.saved_steps_added(tmp_path / "replay.npz", rb) == 5


@dataclass
class _ScalarBatch:
    obs: np.ndarray
    next_obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    gamma_n: np.ndarray
    done: np.ndarray
    weights: np.ndarray
    indices: np.ndarray


class _ScalarReplay(NStepReplay):
    """Another network's replay in a few lines: one float observation per step."""

    def __init__(self, capacity, **kw):
        super().__init__(capacity, **kw)
        self.obs = np.zeros(capacity, np.float32)

    def add(self, worker, obs, action, reward, done):
        slot = self._claim()
        self.obs[slot] = obs
        return self._commit(slot, worker, action, reward, done)

    def _batch(self, idx, next_slots, weights):
        nxt = np.where(self.done[idx], 0.0, self.obs[next_slots])
        return _ScalarBatch(self.obs[idx].copy(), nxt, **self._fields(idx, weights))


def test_n_step_replay__a_subclass_gets_windows_priorities_and_persistence(tmp_path):
    rb = _ScalarReplay(6, n_step=2, gamma=0.5, alpha=1.0)
    for t, (w, r, done) in enumerate([(0, 1.0, False), (1, 10.0, False), (0, 2.0, False), (1, 20.0, True),
                                      (0, 4.0, True)]):
        rb.add(w, float(t), t % 3, r, done)
    seen = {}
    for _ in range(100):
        b = rb.sample(4, 0.5)
        for k, s in enumerate(b.indices):
            seen[float(b.obs[k])] = (float(b.reward[k]), float(b.gamma_n[k]), bool(b.done[k]), float(b.next_obs[k]))
    # stream 0: steps 0, 2, 4 (rewards 1, 2, 4); stream 1: steps 1, 3 (10, 20, done)
    assert seen == {0.0: (1 + 0.5 * 2, 0.25, False, 4.0), 2.0: (2 + 0.5 * 4, 0.25, True, 0.0),
                    4.0: (4.0, 0.5, True, 0.0), 1.0: (10 + 0.5 * 20, 0.25, True, 0.0), 3.0: (20.0, 0.5, True, 0.0)}
    b = rb.sample(4, 0.5)
    rb.update_priorities(b.indices, np.arange(4) + 1.0)
    rb.save(tmp_path / "order.npz")
    back = _ScalarReplay(6, n_step=2, gamma=0.5, alpha=1.0, seed=7)
    back.load(tmp_path / "order.npz")
    for buf in (rb, back):
        for t in range(5, 9):  # the ring wraps: the oldest slots are overwritten in order
            buf.add(t % 2, float(t), 0, 1.0, t == 8)
    x, y = rb.sample(4, 0.5), back.sample(4, 0.5)
    np.testing.assert_array_equal(x.indices, y.indices)
    np.testing.assert_array_equal(x.obs, y.obs)


def _cfg(**over):
    from packbench.learned.config import TrainConfig

    return TrainConfig(**{"replay_capacity": 40, "demo_capacity": 20, "learner_points": 5, "seed": 3, **over})


def _env():
    from packbench.config import EnvConfig

    return EnvConfig(dh=0.1, n_candidates=N)


def test_placement_memory__builds_replay_and_demonstrations_in_one_place():
    from packbench.learned.rainbow import RainbowConfig

    rainbow = RainbowConfig(n_step=2, gamma=0.9, alpha=0.6, priority_eps=1e-3)
    env = _env()
    mem = placement_memory(_cfg(), rainbow, env, points_provider=lambda k: np.zeros((len(k), 5, 3), np.float32))
    grid = env.container.grid_shape(env.dh)
    for buf, capacity, alpha in ((mem.replay, 40, 0.6), (mem.demo, 20, 0.0)):  # demonstrations: uniform
        assert (buf.capacity, buf.n_step, buf.gamma, buf.alpha, buf.priority_eps) == (capacity, 2, 0.9, alpha, 1e-3)
        assert (buf.map_shape, buf.n_candidates, buf.n_points) == (grid, N, 5) and buf.points_provider is not None
    assert placement_memory(_cfg(teacher=None), rainbow, env, lambda k: None).demo is None


def test_memory__add_pads_compact_rows_and_keeps_demonstrations_apart():
    from packbench.learned.envs import Transition
    from packbench.learned.rainbow import RainbowConfig

    provider = lambda k: np.zeros((len(k), 5, 3), np.float32)  # noqa: E731
    mem = placement_memory(_cfg(), RainbowConfig(n_step=1), _env(), provider)
    grid = mem.replay.map_shape
    rows = np.arange(12, dtype=np.float16).reshape(3, 4)
    for t, demo in enumerate((True, False, True)):
        mem.add(Transition(0, np.full(grid, t, np.float16), np.array([0, 0, 0], np.int32), rows,
                           np.array([True, False, True]), 2, 1.0, t == 2, demo))
    assert mem.replay.steps_added == 3 and mem.demo.steps_added == 2 and set(mem.buffers()) == {"replay", "demo"}
    b = mem.replay.sample(3, 1.0)
    np.testing.assert_array_equal(b.candidates[0, :3], rows)
    assert b.mask[0].tolist() == [True, False, True] + [False] * (N - 3)
    assert set(mem.demo.sample(8, 1.0).heightmap[:, 0, 0].tolist()) <= {0.0, 2.0}
    assert Memory(mem.replay).buffers() == {"replay": mem.replay}
