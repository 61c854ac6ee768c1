"""Shapes, masking, equivariance, noise and speed of the candidate-Q network."""


import math

import numpy as np
import pytest
import torch

from packbench.learned.networks import CandidateQNet, NetConfig, NoisyLinear, widen_state_dict
from packbench.types import Container

SMALL = dict(cnn_channels=(8, 8, 8), point_channels=(16, 32), state_dim=32, cand_dim=16,
             head_hidden=32, atoms=11)




def _obs(b=2, n=40, n_valid=(25, 10), nx=32, ny=32, p=64, seed=0):
    """Random observation batch; the first n_valid[k] rows of item k are valid."""
    g = torch.Generator().manual_seed(seed)
    hmap = torch.rand(b, nx, ny, generator=g) * 0.2
    pts = torch.rand(b, p, 3, generator=g) * torch.tensor([0.1, 0.06, 0.05])
    cand = torch.rand(b, n, 4, generator=g) * torch.tensor([6.28, 0.3, 0.3, 0.2])
    mask = torch.zeros(b, n, dtype=torch.bool)
    for k, v in enumerate(n_valid):
        mask[k, :v] = True
    cand[~mask] = 0.0
    return hmap, pts, cand, mask


def _net(**kw):
    return CandidateQNet(NetConfig(**{**SMALL, **kw})).eval()


def test_candidate_q_net__shapes_and_masked_rows_are_minus_inf():
    net = _net()
    hmap, pts, cand, mask = _obs()
    log_p, q = net(hmap, pts, cand, mask)
    assert log_p.shape == (2, 40, 11) and q.shape == (2, 40)
    assert torch.all(torch.isneginf(q[~mask])) and torch.all(torch.isfinite(q[mask]))
    assert torch.allclose(log_p.exp().sum(-1), torch.ones(2, 40), atol=1e-5)
    # Q is the expectation over the support, so it lies inside [v_min, v_max].
    assert q[mask].min() >= 0.0 and q[mask].max() <= 10.0


def test_candidate_q_net__padded_candidate_never_wins_even_with_huge_features():
    net = _net()
    hmap, pts, cand, mask = _obs()
    cand[~mask] = 1e6
    cand[0, 30] = float("nan")
    cand[1, 39] = float("inf")
    log_p, q = net(hmap, pts, cand, mask)
    best = q.argmax(1)
    assert mask[torch.arange(2), best].all()
    assert torch.isfinite(log_p).all()


def test_candidate_q_net__padding_and_invalid_rows_do_not_change_valid_q():
    net = _net()
    hmap, pts, cand, mask = _obs(n_valid=(25, 10))
    _, q_ref = net(hmap, pts, cand, mask)
    # Different padding content, an extra invalid row in the middle and more padding rows:
    # the dueling mean over VALID rows only makes every valid Q value unchanged.
    cand2 = torch.cat([cand, torch.rand(2, 30, 4) * 5], dim=1)
    mask2 = torch.cat([mask, torch.zeros(2, 30, dtype=torch.bool)], dim=1)
    cand2[~mask2] = torch.rand(int((~mask2).sum()), 4) * 100
    log_p2, q2 = net(hmap, pts, cand2, mask2)
    assert torch.allclose(q2[:, :40][mask], q_ref[mask], atol=1e-5)
    mask3 = mask.clone()
    mask3[0, 5] = False  # invalidating a candidate must change the other rows' advantage mean
    _, q3 = net(hmap, pts, cand, mask3)
    assert not torch.allclose(q3[0, :5], q_ref[0, :5], atol=1e-6)
    assert torch.allclose(q3[1], q_ref[1])


def test_candidate_q_net__permuting_candidates_permutes_q():
    net = _net()
    hmap, pts, cand, mask = _obs(b=1, n=40, n_valid=(40,))
    _, q = net(hmap, pts, cand, mask)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(3))
    _, q_perm = net(hmap, pts, cand[:, perm], mask[:, perm])
    assert torch.allclose(q_perm, q[:, perm], atol=1e-5)


def test_candidate_q_net__permutation_with_interleaved_padding_permutes_q():
    net = _net()
    hmap, pts, cand, mask = _obs(b=2, n=40, n_valid=(25, 10))
    _, q = net(hmap, pts, cand, mask)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(4))
    _, q_perm = net(hmap, pts, cand[:, perm], mask[:, perm])
    m = mask[:, perm]
    assert torch.allclose(q_perm[m], q[:, perm][m], atol=1e-5) and torch.isneginf(q_perm[~m]).all()


def test_net_config__from_dict_round_trip_and_unknown_key():
    from packbench.config import ConfigError, to_dict

    cfg = NetConfig(**SMALL, container=Container(0.4, 0.3, 0.2))
    assert NetConfig.from_dict(to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="widht"):
        NetConfig.from_dict({"widht": 3})


@pytest.mark.parametrize("shape", [(16, 24), (32, 32), (45, 45), (3, 5)])
def test_candidate_q_net__any_heightmap_size_works(shape):
    net = _net(container=Container(0.45, 0.45, 0.3))
    hmap, pts, cand, mask = _obs(nx=shape[0], ny=shape[1])
    log_p, q = net(hmap, pts, cand, mask)
    assert q.shape == (2, 40) and torch.isfinite(q[mask]).all()


def test_candidate_q_net__no_valid_candidate_gives_minus_inf_everywhere():
    net = _net()
    hmap, pts, cand, mask = _obs(n_valid=(0, 3))
    log_p, q = net(hmap, pts, cand, mask)
    assert torch.isneginf(q[0]).all() and torch.isfinite(log_p).all()


def test_candidate_q_net__same_seed_same_weights_and_global_rng_untouched():
    before = torch.random.get_rng_state()
    a, b, c = _net(seed=4), _net(seed=4), _net(seed=5)
    assert torch.equal(torch.random.get_rng_state(), before)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["conv1.weight"], sc["conv1.weight"])


def test_noisy_linear__eval_is_noise_free_train_resamples():
    gen = torch.Generator().manual_seed(0)
    layer = NoisyLinear(6, 4, 0.5)
    layer.reset_parameters(gen)
    x = torch.randn(3, 6, generator=gen)
    layer.eval()
    y0 = layer(x)
    layer.reset_noise(gen)
    assert torch.equal(layer(x), y0)
    assert torch.allclose(y0, x @ layer.weight_mu.T + layer.bias_mu)
    layer.train()
    layer.reset_noise(gen)
    y1 = layer(x)
    layer.reset_noise(gen)
    y2 = layer(x)
    assert not torch.allclose(y1, y0) and not torch.allclose(y1, y2)
    # The factorised form equals the explicit (out, in) noise matrix.
    w = layer.weight_mu + layer.weight_sigma * torch.outer(layer.eps_out, layer.eps_in)
    bias = layer.bias_mu + layer.bias_sigma * layer.eps_out
    assert torch.allclose(y2, x @ w.T + bias, atol=1e-6)


def test_candidate_q_net__gradients_finite_with_garbage_padding():
    net = _net().train()
    net.reset_noise()
    hmap, pts, cand, mask = _obs()
    cand[~mask] = float("nan")
    log_p, _ = net(hmap, pts, cand, mask)
    log_p[mask].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def _footprint_by_hand(hmap, cand, ext, dh=0.01, sz=0.30):
    """Loops over cells: mean height under the snapped footprint, lz - mean, side strips - lz."""
    nx, ny = hmap.shape
    th, lx, ly, lz = cand
    c, s = abs(np.cos(th)), abs(np.sin(th))
    wx, wy = c * ext[0] + s * ext[1], s * ext[0] + c * ext[1]
    i0, j0 = min(int(round(lx / dh)), nx - 1), min(int(round(ly / dh)), ny - 1)
    i1, j1 = max(min(int(round((lx + wx) / dh)), nx), i0 + 1), max(min(int(round((ly + wy) / dh)), ny), j0 + 1)

    def mean(a0, a1, c0, c1):
        cells = [hmap[i, j] for i in range(a0, a1) for j in range(c0, c1) if 0 <= i < nx and 0 <= j < ny]
        return float(np.mean(cells)) if cells else sz

    under = mean(i0, i1, j0, j1)
    sides = [mean(i0 - 1, i0, j0, j1), mean(i1, i1 + 1, j0, j1), mean(i0, i1, j0 - 1, j0), mean(i0, i1, j1, j1 + 1)]
    return np.clip(np.array([under, lz - under] + [v - lz for v in sides]) / sz, -1, 1)


def test_footprint_features__match_cell_loops_walls_included():
    net = _net()
    hmap, pts, cand, mask = _obs(n=30, n_valid=(30, 30))
    cand[0, 0] = torch.tensor([0.0, 0.0, 0.0, 0.05])  # against the -x and -y walls
    cand[1, 0] = torch.tensor([math.pi / 2, 0.28, 0.30, 0.1])  # footprint clipped at +x/+y
    ext = pts.amax(dim=1) - pts.amin(dim=1)
    got = net._footprint(hmap, net._candidate_features(cand, ext))
    for b in range(2):
        for n in range(30):
            want = _footprint_by_hand(hmap[b].double().numpy(), cand[b, n].double().numpy(), ext[b].double().numpy())
            np.testing.assert_allclose(got[b, n].numpy(), want, atol=1e-4, err_msg=f"item {b} row {n}")
    assert got[0, 0, 2] == pytest.approx((0.30 - 0.05) / 0.30, abs=1e-5)  # the -x wall counts as sz


def test_widen_state_dict__a_network_without_footprint_features_keeps_its_q_values():
    old = _net(footprint_features=False)
    new = _net()
    new.load_state_dict(widen_state_dict(old.state_dict(), new))
    obs = _obs()
    with torch.no_grad():
        q_old, q_new = old(*obs)[1], new(*obs)[1]
    assert torch.equal(torch.isneginf(q_old), torch.isneginf(q_new))
    torch.testing.assert_close(q_new[obs[3]], q_old[obs[3]])
    with pytest.raises(RuntimeError):  # an incompatible network is still refused by load_state_dict
        _net(cand_dim=8).load_state_dict(widen_state_dict(old.state_dict(), _net(cand_dim=8)))


def test_pointnet__encodes_repeated_clouds_once_with_the_same_features():
    from packbench.learned.encoders import PointNet

    torch.manual_seed(0)
    net = PointNet((16, 32))
    clouds = torch.rand(3, 20, 3)
    batch = clouds[torch.tensor([[0, 1, 0, 2], [2, 2, 1, 0]])]  # (2, 4, 20, 3), repeats
    calls = []
    net._encode = lambda pts, f=net._encode: calls.append(len(pts)) or f(pts)
    feats = net(batch)
    assert feats.shape == (2, 4, 32) and calls == [3]
    each = torch.stack([net._encode(c[None])[0] for c in batch.reshape(-1, 20, 3)]).reshape(2, 4, 32)
    torch.testing.assert_close(feats, each)
