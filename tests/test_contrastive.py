"""Tests for the CAD-sequence / point-cloud contrastive alignment (img2cadseq/models/contrastive.py)."""
import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from img2cadseq.models.contrastive import (CADSequenceEncoder, ContrastiveAligner, ContrastiveConfig,
                                           LearnableTemperature, bootstrap, info_nce, retrieval_accuracy,
                                           summary_positions)

VOCAB, SEQ_LEN, EMBED = 40, 12, 16
TINY = dict(vocab_size=VOCAB, seq_len=SEQ_LEN, width=32, depth=2, heads=2, embed_dim=EMBED)


pytestmark = pytest.mark.usefixtures("one_thread")


class MaxPoolPointEncoder(nn.Module):
    """Per-point MLP + max-pool, (B, M, 3) -> {"z": (B, out_dim)} (like a UA-DGCNN's dict)."""

    def __init__(self, out_dim: int = EMBED, hidden: int = 32):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(3, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.head = nn.Linear(hidden, out_dim)
        self.seen_sizes: list[int] = []

    def forward(self, points):
        self.seen_sizes.append(points.shape[1])
        return {"z": self.head(self.mlp(points).amax(dim=1))}


def random_sequences(B, L, g, min_len=3):
    """(B, L) rows of random codes, END, then PAD; lengths vary in min_len..L-1."""
    tokens = torch.zeros(B, L, dtype=torch.long)
    lengths = torch.randint(min_len, L, (B,), generator=g)
    for i, n in enumerate(lengths.tolist()):
        tokens[i, :n] = torch.randint(2, VOCAB, (n,), generator=g)
        tokens[i, n] = 1
    return tokens


# 1. info_nce ----------------------------------------------------------------------------

def unit(*v):
    n = math.sqrt(sum(x * x for x in v))
    return [x / n for x in v]


def hand_info_nce(zs, zp, tau):
    """The formula with explicit loops over the 2B anchors and their 2B-1 others."""
    z = [unit(*v) for v in zs + zp]
    B = len(zs)
    cos = lambda a, b: sum(x * y for x, y in zip(z[a], z[b]))
    total = 0.0
    for a in range(2 * B):
        pos = a + B if a < B else a - B
        denom = sum(math.exp(cos(a, k) / tau) for k in range(2 * B) if k != a)
        total += -math.log(math.exp(cos(a, pos) / tau) / denom)
    return total / (2 * B)


def test_info_nce_matches_hand_computation():
    zs = [[1.0, 0.0, 0.0], [0.6, 0.8, 0.0]]
    zp = [[0.8, 0.6, 0.0], [0.0, 0.6, 0.8]]
    # unnormalised inputs: the loss uses cosine similarity
    loss, logits = info_nce(torch.tensor(zs) * 3.0, torch.tensor(zp) * 0.5, torch.tensor(0.5))
    assert loss.item() == pytest.approx(hand_info_nce(zs, zp, 0.5), rel=1e-6)
    expected_logits = torch.tensor([[0.8, 0.0], [0.96, 0.48]]) / 0.5
    torch.testing.assert_close(logits, expected_logits, rtol=1e-6, atol=1e-6)


def test_info_nce_prefers_matched_pairs_and_is_symmetric():
    z = torch.eye(4)
    matched, _ = info_nce(z, z, 0.1)
    shuffled, _ = info_nce(z, z[[1, 2, 3, 0]], 0.1)
    assert matched.item() < shuffled.item() - 1.0
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g)
    loss_ab, logits_ab = info_nce(a, b, 0.3)
    loss_ba, logits_ba = info_nce(b, a, 0.3)
    assert loss_ab.item() == pytest.approx(loss_ba.item(), rel=1e-6)
    torch.testing.assert_close(logits_ab, logits_ba.T)
    assert retrieval_accuracy(z, z) == 1.0
    assert retrieval_accuracy(z, z[[1, 2, 3, 0]]) == 0.0


def test_info_nce_rejects_bad_shapes():
    with pytest.raises(ValueError):
        info_nce(torch.randn(3, 4), torch.randn(3, 5), 0.1)
    with pytest.raises(ValueError):
        info_nce(torch.randn(1, 4), torch.randn(1, 4), 0.1)


# 2. temperature -------------------------------------------------------------------------

def test_a_fixed_temperature_gets_no_gradient_and_keeps_the_export_layout():
    fixed = LearnableTemperature(init=0.05, min=0.01, learnable=False)
    z = torch.eye(4, requires_grad=True)
    loss, _ = info_nce(z, z, fixed())
    loss.backward()
    assert fixed.log_scale.grad is None and not fixed.log_scale.requires_grad
    assert fixed().item() == pytest.approx(0.05, rel=1e-6)
    assert set(fixed.state_dict()) == set(LearnableTemperature().state_dict())


def test_temperature_is_learnable_and_bounded():
    temp = LearnableTemperature(init=0.07, min=0.01)
    assert temp().item() == pytest.approx(0.07, rel=1e-6)
    z = torch.eye(4)
    loss, _ = info_nce(z, z, temp())
    loss.backward()
    assert temp.log_scale.grad is not None and temp.log_scale.grad.abs().item() > 0
    # perfectly separated pairs push tau down as far as it goes: it stops at the minimum
    opt = torch.optim.Adam(temp.parameters(), lr=0.5)
    for _ in range(50):
        loss, _ = info_nce(z, z, temp())
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert temp().item() >= 0.01 * (1 - 1e-6)
    assert temp().item() == pytest.approx(0.01, rel=1e-5)
    with torch.no_grad():
        temp.log_scale.fill_(100.0)
    assert temp().item() == pytest.approx(0.01, rel=1e-5)
    with pytest.raises(ValueError):
        LearnableTemperature(init=0.005, min=0.01)


# 3. sequence encoder --------------------------------------------------------------------

def test_config_validation():
    with pytest.raises(ValueError):
        ContrastiveConfig(**{**TINY, "heads": 3})
    with pytest.raises(ValueError):
        ContrastiveConfig(**{**TINY, "init_temperature": 0.001})
    with pytest.raises(ValueError):
        ContrastiveConfig(**{**TINY, "pad_id": VOCAB})


def test_summary_positions():
    tokens = torch.tensor([[5, 6, 1, 0, 0],
                           [5, 6, 7, 8, 1],
                           [5, 1, 9, 9, 0],    # junk after END: still read at END
                           [5, 6, 7, 0, 0],    # no END: last non-PAD
                           [0, 0, 0, 0, 0]])   # all PAD: position 0
    assert summary_positions(tokens).tolist() == [2, 4, 1, 2, 0]


def test_sequence_encoder_reads_only_up_to_end():
    torch.manual_seed(0)
    enc = CADSequenceEncoder(ContrastiveConfig(**TINY)).eval()
    short = torch.tensor([[5, 17, 23, 1, 0, 0, 0, 0],
                          [7, 3, 1, 0, 0, 0, 0, 0]])
    with torch.no_grad():
        z = enc(short)
        assert z.shape == (2, EMBED)
        # more PAD appended (up to seq_len)
        z_long = enc(F.pad(short, (0, SEQ_LEN - short.shape[1]), value=0))
        torch.testing.assert_close(z_long, z, rtol=1e-5, atol=1e-6)
        # tokens after END replaced: PAD vs junk gives the same z_S
        junk = short.clone()
        junk[0, 4:6] = torch.tensor([9, 9])
        torch.testing.assert_close(enc(junk), z, rtol=1e-5, atol=1e-6)
        # a real token changed: z_S of that row changes, the other row does not
        edited = short.clone()
        edited[0, 1] = 18
        z_edit = enc(edited)
        assert (z_edit[0] - z[0]).abs().max().item() > 1e-4
        torch.testing.assert_close(z_edit[1], z[1], rtol=1e-5, atol=1e-6)
        # all-PAD row and too-long input
        assert torch.isfinite(enc(torch.zeros(1, SEQ_LEN, dtype=torch.long))).all()
        with pytest.raises(ValueError):
            enc(torch.zeros(1, SEQ_LEN + 1, dtype=torch.long))


# 4. bootstrap ---------------------------------------------------------------------------

def test_bootstrap_draws_distinct_points_per_row():
    B, N, C, n = 4, 20, 3, 8
    # every point is unique and encodes its own index: index = value[..., 0] // C - row * N
    points = torch.arange(B * N * C, dtype=torch.float32).view(B, N, C)
    out = bootstrap(points, n, torch.Generator().manual_seed(0))
    assert out.shape == (B, n, C)
    idx = out[..., 0].long() // C - torch.arange(B)[:, None] * N
    assert ((0 <= idx) & (idx < N)).all()
    torch.testing.assert_close(out, points.gather(1, idx[..., None].expand(B, n, C)))
    assert all(len(set(row)) == n for row in idx.tolist())
    assert len({tuple(sorted(row)) for row in idx.tolist()}) > 1
    again = bootstrap(points, n, torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, out)
    other = bootstrap(points, n, torch.Generator().manual_seed(1))
    assert not torch.equal(other, out)
    assert bootstrap(points, N) is points
    assert bootstrap(points, N + 5) is points


# 5. aligner -----------------------------------------------------------------------------

def test_aligner_bootstraps_only_in_training():
    torch.manual_seed(0)
    cfg = ContrastiveConfig(**{**TINY, "depth": 1, "bootstrap_points": 32})
    pe = MaxPoolPointEncoder()
    model = ContrastiveAligner(cfg, pe)
    g = torch.Generator().manual_seed(0)
    tokens, points = random_sequences(3, SEQ_LEN, g), torch.randn(3, 64, 3, generator=g)
    out = model(tokens, points, generator=g)
    assert set(out) == {"loss", "logits", "z_s", "z_p", "tau"}
    assert out["logits"].shape == (3, 3) and out["z_s"].shape == out["z_p"].shape == (3, EMBED)
    model.eval()
    model(tokens, points)
    assert pe.seen_sizes == [32, 64]
    # a point encoder returning a plain tensor works too
    plain = ContrastiveAligner(cfg, nn.Sequential(nn.Flatten(), nn.LazyLinear(EMBED))).eval()
    assert plain(tokens, points)["z_p"].shape == (3, EMBED)


def test_training_aligns_matched_pairs():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    B = 8
    cfg = ContrastiveConfig(**{**TINY, "depth": 1, "bootstrap_points": 32, "init_temperature": 0.1})
    model = ContrastiveAligner(cfg, MaxPoolPointEncoder())
    tokens = random_sequences(B, SEQ_LEN, g)
    # each cloud: noise around its own random centre and scale
    points = (torch.randn(B, 1, 3, generator=g)
              + torch.randn(B, 64, 3, generator=g) * (0.2 + 0.3 * torch.rand(B, 1, 1, generator=g)))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    model.train()
    for _ in range(80):
        out = model(tokens, points, generator=g)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    model.eval()
    with torch.no_grad():
        out = model(tokens, points)
    cos = out["logits"] * out["tau"]
    diag = cos.diagonal().mean().item()
    off = cos[~torch.eye(B, dtype=torch.bool)].mean().item()
    assert diag > off + 0.3, (diag, off)
    assert retrieval_accuracy(out["z_s"], out["z_p"]) >= 0.75
    assert sum(losses[-5:]) / 5 < losses[0] - 0.5, (losses[0], losses[-5:])
