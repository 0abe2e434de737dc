"""Known-answer tests for the Uncertainty-Aware DGCNN (img2cadseq/models/uadgcnn.py)."""
import math

import pytest
import torch
import torch.nn.functional as F

from img2cadseq.models.point_ops import knn
from img2cadseq.models.uadgcnn import (UADGCNN, EdgeConv, ImportanceNet, PointEncoder, UADGCNNConfig,
                                       importance_loss, importance_target, resample, resampling_probs)

TINY = dict(k=8, edge_dims=(16, 16, 16, 16), encoder_edge_dims=(16, 16, 16, 16), embed_dim=32, out_dim=16,
            n_out=64)
N, M = 256, 64


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny(**kw):
    return UADGCNNConfig(**{**TINY, **kw})


def cube_surface(n, half=0.75, seed=0):
    """n points uniform on the surface of [-half, half]^3 -> (points (n, 3), distance to the nearest of its 12 edges (n,))."""
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(n, 3, generator=g) * 2 - 1) * half
    axis = torch.randint(0, 3, (n,), generator=g)
    sign = torch.randint(0, 2, (n,), generator=g).float() * 2 - 1
    p[torch.arange(n), axis] = sign * half
    # on a face one gap (half - |c|) is 0; the nearest edge is the next-smallest gap away
    d = (half - p.abs()).sort(dim=-1).values[:, 1]
    return p, d


# --------------------------------------------------------------------- config


@pytest.mark.parametrize("bad", [dict(lam=-0.1), dict(lam=1.5), dict(beta=-1.0), dict(k=0),
                                 dict(edge_dims=(16, 16, 16)), dict(sigma=0.0)])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        UADGCNNConfig(**bad)


# --------------------------------------------------------------------- resampling distribution


def test_probs_rows_sum_to_one():
    s = torch.rand(3, N, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for lam, beta in [(0.0, 5.0), (0.5, 5.0), (1.0, 0.0), (1.0, 50.0), (0.3, 200.0)]:
        p = resampling_probs(s, lam, beta)
        assert p.dtype == torch.float64 and (p >= 0).all()
        torch.testing.assert_close(p.sum(-1), torch.ones(3, dtype=torch.float64), rtol=0, atol=1e-6)


def test_probs_uniform_limits():
    s = torch.rand(2, N, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    uniform = torch.full_like(s, 1.0 / N)
    torch.testing.assert_close(resampling_probs(s, 0.0, 5.0), uniform, rtol=0, atol=1e-15)
    torch.testing.assert_close(resampling_probs(s, 1.0, 0.0), uniform, rtol=0, atol=1e-15)


def test_probs_large_beta_concentrates_on_top_points():
    s = torch.zeros(1, N)
    top = torch.tensor([3, 50, 100, 200, 255])
    s[0, top] = 1.0
    p = resampling_probs(s, 1.0, 50.0)
    assert p[0, top].sum() > 0.99


def test_probs_monotone_in_score():
    s = torch.rand(1, N, generator=torch.Generator().manual_seed(2)).sort(dim=-1).values
    p = resampling_probs(s, 0.5, 5.0)
    assert (p[0, 1:] >= p[0, :-1]).all()


def test_probs_known_answer():
    # beta = 2 ln 2: exp(beta * s) = (1, 2, 4, 1), so the saliency term is (1, 2, 4, 1) / 8
    s = torch.tensor([[0.0, 0.5, 1.0, 0.0]], dtype=torch.float64)
    p = resampling_probs(s, 0.5, 2 * math.log(2))
    expected = torch.tensor([[3.0, 4.0, 6.0, 3.0]], dtype=torch.float64) / 16
    torch.testing.assert_close(p, expected, rtol=0, atol=1e-12)


def test_probs_reject_bad_mixture():
    with pytest.raises(ValueError):
        resampling_probs(torch.rand(1, 4), 1.2, 1.0)
    with pytest.raises(ValueError):
        resampling_probs(torch.rand(1, 4), 0.5, -1.0)


# --------------------------------------------------------------------- resample


def test_resample_distinct_and_gathered():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(2, N, 5, generator=g)
    s = torch.rand(2, N, generator=g)
    idx, ref = resample(pts, s, M, 0.5, 5.0, torch.Generator().manual_seed(1))
    assert idx.shape == (2, M) and idx.dtype == torch.long and ref.shape == (2, M, 5)
    for b in range(2):
        assert len(set(idx[b].tolist())) == M
        torch.testing.assert_close(ref[b], pts[b, idx[b]], rtol=0, atol=0)


def test_resample_seeded_is_deterministic():
    pts, s = torch.randn(1, N, 3), torch.rand(1, N)
    a, _ = resample(pts, s, M, 0.5, 5.0, torch.Generator().manual_seed(7))
    b, _ = resample(pts, s, M, 0.5, 5.0, torch.Generator().manual_seed(7))
    c, _ = resample(pts, s, M, 0.5, 5.0, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_resample_takes_salient_subset_first():
    pts = torch.randn(1, N, 3)
    s = torch.zeros(1, N)
    subset = {7, 8, 90, 180, 250}
    s[0, list(subset)] = 1.0
    idx, _ = resample(pts, s, 20, 1.0, 50.0, torch.Generator().manual_seed(0))
    assert set(idx[0, :5].tolist()) == subset


def test_resample_m_at_least_n_returns_every_point():
    pts, s = torch.randn(2, 10, 3), torch.rand(2, 10)
    idx, ref = resample(pts, s, 25, 0.5, 5.0, torch.Generator().manual_seed(0))
    assert idx.shape == (2, 10) and ref.shape == (2, 10, 3)
    assert all(sorted(row) == list(range(10)) for row in idx.tolist())


def test_resample_first_draw_frequencies_match_probs():
    # one draw per row over many identical rows: the empirical frequencies estimate p
    s = torch.tensor([[0.0, 0.5, 1.0, 0.0]]).expand(20000, -1)
    pts = torch.zeros(20000, 4, 3)
    idx, _ = resample(pts, s, 1, 0.5, 2 * math.log(2), torch.Generator().manual_seed(0))
    freq = torch.bincount(idx[:, 0], minlength=4).double() / 20000
    torch.testing.assert_close(freq, torch.tensor([3.0, 4.0, 6.0, 3.0], dtype=torch.float64) / 16,
                               rtol=0, atol=0.015)


# --------------------------------------------------------------------- EdgeConv / knn


def test_edgeconv_graph_is_true_nearest_neighbours():
    g = torch.Generator().manual_seed(0)
    ax = torch.arange(6, dtype=torch.float32) / 5
    grid = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), dim=-1).reshape(1, -1, 3)
    # a small jitter breaks the grid's distance ties, so the neighbour sets are unique
    grid = grid + 0.01 * torch.randn(grid.shape, generator=g)
    conv = EdgeConv(3, 8, k=7, chunk=50)
    idx = conv.graph(grid)
    brute = torch.cdist(grid, grid).topk(7, dim=-1, largest=False).indices
    assert idx.shape == (1, 216, 7) and not idx.requires_grad
    assert all(set(a) == set(b) for a, b in zip(idx[0].tolist(), brute[0].tolist()))


def test_edgeconv_matches_reference_formula():
    torch.manual_seed(0)
    conv = EdgeConv(5, 12, k=6)
    x = torch.randn(2, 40, 5)
    idx = conv.graph(x)
    nb = x.gather(1, idx.reshape(2, -1, 1).expand(-1, -1, 5)).reshape(2, 40, 6, 5)
    xi = x[:, :, None].expand_as(nb)
    ref = F.leaky_relu(conv.norm(conv.lin(torch.cat([xi, nb - xi], dim=-1))), 0.2).amax(dim=2)
    torch.testing.assert_close(conv(x), ref, rtol=1e-5, atol=1e-5)


def test_large_cloud_backward_keeps_no_n_by_n_tensor():
    n = 4096
    torch.manual_seed(0)
    model = UADGCNN(tiny())
    pts = torch.rand(1, n, 3) * 1.5 - 0.75
    assert not knn(pts.requires_grad_(), 8).requires_grad
    pts = pts.detach()
    saved = []

    def pack(t):
        saved.append(t.numel())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = model(pts, torch.Generator().manual_seed(0))
        loss = importance_loss(out["logits"], torch.zeros(1, n)) + out["z"].square().mean()
    loss.backward()
    assert out["refined"].shape == (1, 64, 3)
    assert max(saved) < n * n // 8  # the biggest is an edge tensor, (N, k, 16) here
    assert all(p.grad is not None for p in model.importance.parameters())
    assert all(p.grad is not None for p in model.encoder.parameters())


# --------------------------------------------------------------------- shapes, targets


def test_output_shapes_and_score_range():
    torch.manual_seed(0)
    model = UADGCNN(tiny())
    pts = torch.randn(2, N, 3)
    out = model(pts, torch.Generator().manual_seed(0))
    assert out["scores"].shape == out["logits"].shape == (2, N)
    assert out["idx"].shape == (2, M) and out["refined"].shape == (2, M, 3) and out["z"].shape == (2, 16)
    assert ((out["scores"] >= 0) & (out["scores"] <= 1)).all()
    torch.testing.assert_close(out["refined"], pts.gather(1, out["idx"][..., None].expand(-1, -1, 3)))
    # per-call overrides of m / lam / beta, and the inference shortcut
    out = model(pts, torch.Generator().manual_seed(0), m=10, lam=1.0, beta=0.0)
    assert out["idx"].shape == (2, 10)
    assert model.embed(pts, torch.Generator().manual_seed(0)).shape == (2, 16)
    assert ImportanceNet(tiny())(pts).shape == (2, N)
    assert PointEncoder(tiny())(pts[:, :M]).shape == (2, 16)


def test_importance_target_known_answers():
    sigma = 0.02
    d = torch.tensor([[0.0, sigma, 2 * sigma, float("inf"), float("nan"), 1e30, -sigma]])
    t = importance_target(d, sigma)
    expected = torch.tensor([[1.0, math.exp(-1), math.exp(-4), 0.0, 0.0, 0.0, math.exp(-1)]])
    torch.testing.assert_close(t, expected, rtol=1e-6, atol=1e-7)
    assert torch.isfinite(t).all()


def test_importance_loss_is_bce():
    logits, target = torch.tensor([[0.0, 2.0]]), torch.tensor([[1.0, 0.0]])
    expected = (math.log(2) + math.log(1 + math.exp(2))) / 2
    assert importance_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)


# --------------------------------------------------------------------- learning, invariance


def test_importance_net_learns_cube_edges():
    pts, d = cube_surface(N)
    target = importance_target(d, 0.15)[None]
    pts = pts[None]
    edge, face = target[0] > 0.5, target[0] < 0.05
    assert edge.sum() > 20 and face.sum() > 20
    torch.manual_seed(0)
    net = ImportanceNet(tiny())
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(60):
        loss = importance_loss(net.logits(pts), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        s = net(pts)[0]
    assert s[edge].mean() > s[face].mean() + 0.2


def test_encoder_is_permutation_invariant():
    torch.manual_seed(0)
    enc = PointEncoder(tiny(dropout=0.1)).eval()
    pts = torch.randn(2, M, 3)
    perm = torch.randperm(M)
    with torch.no_grad():
        torch.testing.assert_close(enc(pts[:, perm]), enc(pts), rtol=0, atol=1e-5)
