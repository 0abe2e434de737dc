"""Known-answer tests for the absorbing-state VQ-Diffusion (img2cadseq/models/diffusion.py)."""
import math

import pytest
import torch
import torch.nn.functional as F

from img2cadseq.models.diffusion import (AbsorbingSchedule, DiffusionConfig, VQDiffusion, guided_log_probs,
                                         pack_condition, truncate_log_probs)

TINY = dict(width=32, depth=2, heads=2, cond_dim=4, dropout=0.0)
SEQ_A = [0, 1, 2, 3, 4, 5, 6, 7]
SEQ_B = [7, 6, 5, 4, 3, 2, 1, 0]


pytestmark = pytest.mark.usefixtures("one_thread")


def uniform_log_p(B, L, K):
    return torch.full((B, L, K), -math.log(K))


def near_one_hot_log_p(x0, K, eps=1e-6):
    p = F.one_hot(x0, K).float() * (1 - K * eps) + eps
    return p.log()


def train(model, x0_pool, cond_pool=None, steps=300, batch=32, lr=3e-3, seed=0):
    """AdamW on random rows of the pool; returns the loss history."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    model.train()
    history = []
    for _ in range(steps):
        idx = torch.randint(0, x0_pool.shape[0], (batch,), generator=g)
        cond = None if cond_pool is None else cond_pool[idx]
        out = model.training_loss(x0_pool[idx], cond, generator=g)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        history.append(out["loss"].item())
    model.eval()
    return history


def match_rate(samples, seqs):
    hit = (samples[:, None, :] == seqs[None]).all(-1)   # (n, len(seqs))
    return hit.any(-1).float().mean().item(), hit


# 1. marginals ---------------------------------------------------------------------------

def test_add_noise_masked_fraction_matches_schedule_and_marginal():
    T, K = 100, 5
    sched = AbsorbingSchedule(T, mask_id=K)
    g = torch.Generator().manual_seed(0)
    B, L = 4, 5000
    x0 = torch.randint(0, K, (B, L), generator=g)
    for t_val in [0, 1, 10, 37, 50, 90, 99, 100]:
        t = torch.full((B,), t_val)
        x_t = sched.add_noise(x0, t, generator=g)
        masked = x_t == K
        assert torch.equal(x_t[~masked], x0[~masked])        # unmasked tokens are untouched
        p = 1 - sched.alpha_bar(t)[0].item()
        assert p == pytest.approx(t_val / T)
        n = B * L
        tol = 5 * math.sqrt(p * (1 - p) / n) + 1e-12
        assert abs(masked.float().mean().item() - p) <= tol, t_val

        q = sched.q_xt_given_x0_log_probs(x0[:, :7], t).exp()
        assert q.shape == (B, 7, K + 1)
        assert torch.allclose(q.sum(-1), torch.ones(B, 7), atol=1e-5)
        assert torch.allclose(q[..., K], torch.full((B, 7), p), atol=1e-6)
        assert torch.allclose(q.gather(-1, x0[:, :7, None])[..., 0], torch.full((B, 7), 1 - p), atol=1e-6)


def test_alpha_bar_is_linear_with_endpoints():
    sched = AbsorbingSchedule(10, mask_id=3)
    ab = sched.alpha_bar(torch.arange(11))
    assert torch.allclose(ab, 1 - torch.arange(11) / 10)
    assert ab[0] == 1 and ab[-1] == 0


# 2. posterior ---------------------------------------------------------------------------

def test_posterior_closed_form_for_masked_x_t_with_one_hot_x0():
    T, K, L = 10, 6, 4
    sched = AbsorbingSchedule(T, mask_id=K)
    x0 = torch.tensor([[0, 3, 5, 2]])
    x_t = torch.full((1, L), K)
    log_x0 = near_one_hot_log_p(x0, K, eps=0.0).clamp(min=-1e4)
    for t_val in range(1, T + 1):
        t, s = torch.tensor([t_val]), torch.tensor([t_val - 1])
        post = sched.posterior_log_probs(log_x0, x_t, t, s).exp()
        assert post.shape == (1, L, K + 1)
        on_x0 = post.gather(-1, x0[..., None])[..., 0]
        assert torch.allclose(on_x0, torch.full((1, L), 1 / t_val), atol=1e-6)        # linear: 1/t
        assert torch.allclose(post[..., K], torch.full((1, L), (t_val - 1) / t_val), atol=1e-6)
        assert torch.allclose(post.sum(-1), torch.ones(1, L), atol=1e-5)


def test_posterior_keeps_unmasked_tokens_and_rows_sum_to_one():
    T, K, B, L = 10, 6, 3, 5
    sched = AbsorbingSchedule(T, mask_id=K)
    g = torch.Generator().manual_seed(1)
    log_p = F.log_softmax(torch.randn(B, L, K, generator=g) * 3, -1)
    x_t = torch.randint(0, K, (B, L), generator=g)
    x_t[:, ::2] = K
    t = torch.tensor([1, 5, 10])
    post = sched.posterior_log_probs(log_p, x_t, t, t - 1)
    assert torch.isfinite(post).all()
    prob = post.exp()
    assert torch.allclose(prob.sum(-1), torch.ones(B, L), atol=1e-5)
    kept = x_t != K
    on_x_t = prob[kept].gather(-1, x_t[kept][:, None])[:, 0]
    assert torch.allclose(on_x_t, torch.ones_like(on_x_t), atol=1e-6)
    # a masked x_t: p(x0 = k) / t on the real ids, (t - 1) / t on the mask
    m = ~kept
    scale = (1 / t.float())[:, None, None].expand(B, L, 1)[m]
    assert torch.allclose(prob[m][:, :K], log_p.exp()[m] * scale, atol=1e-6)
    assert torch.allclose(prob[m][:, K], 1 - scale[:, 0], atol=1e-6)


def test_posterior_with_fewer_steps_uses_alpha_bar_of_s():
    T, K = 10, 4
    sched = AbsorbingSchedule(T, mask_id=K)
    log_p = torch.log(torch.tensor([[[0.1, 0.2, 0.3, 0.4]]]))
    x_t = torch.tensor([[K]])
    for t_val, s_val in [(10, 4), (7, 2), (3, 0)]:
        ab_t, ab_s = 1 - t_val / T, 1 - s_val / T
        prob = sched.posterior_log_probs(log_p, x_t, torch.tensor([t_val]), torch.tensor([s_val])).exp()[0, 0]
        expect = torch.tensor([0.1, 0.2, 0.3, 0.4]) * (ab_s - ab_t) / (1 - ab_t)
        assert torch.allclose(prob[:K], expect, atol=1e-6)
        assert prob[K].item() == pytest.approx((1 - ab_s) / (1 - ab_t), abs=1e-6)
    # s = 0: nothing stays masked
    assert prob[K].item() < 1e-20 and prob[:K].sum().item() == pytest.approx(1.0, abs=1e-6)


def test_posterior_is_finite_with_minus_inf_and_extreme_inputs():
    sched = AbsorbingSchedule(100, mask_id=3)
    log_p = torch.tensor([[[0.0, float("-inf"), float("-inf")]]])
    post = sched.posterior_log_probs(log_p, torch.tensor([[3]]), torch.tensor([100]), torch.tensor([0]))
    assert torch.isfinite(post).all()


# 3. the loss ----------------------------------------------------------------------------

def test_vlb_uniform_predictor_known_answers():
    T, K, B, L = 10, 7, 4, 64
    sched = AbsorbingSchedule(T, mask_id=K)
    g = torch.Generator().manual_seed(2)
    x0 = torch.randint(0, K, (B, L), generator=g)
    for t_val in [1, 2, 5, T]:
        t = torch.full((B,), t_val)
        x_t = sched.add_noise(x0, t, generator=g)
        frac = (x_t == K).float().mean(-1)
        kl = sched.vlb_loss(uniform_log_p(B, L, K), x0, x_t, t)
        assert kl.shape == (B,)
        # a masked position: q = (1/t on x0, (t-1)/t on mask), p = (1/(tK) each, (t-1)/t) -> log(K)/t
        assert torch.allclose(kl, frac * math.log(K) / t_val, atol=1e-5), t_val
    assert torch.allclose(frac, torch.ones(B))   # t = T masks everything
    assert torch.allclose(kl, torch.full((B,), math.log(K) / T), atol=1e-5)


def test_vlb_at_t1_is_the_decoder_nll_on_masked_positions():
    T, K, B, L = 10, 5, 2, 32
    sched = AbsorbingSchedule(T, mask_id=K)
    g = torch.Generator().manual_seed(3)
    x0 = torch.randint(0, K, (B, L), generator=g)
    x_t = torch.where(torch.rand(B, L, generator=g) < 0.5, K, x0)
    log_p = F.log_softmax(torch.randn(B, L, K, generator=g), -1)
    kl = sched.vlb_loss(log_p, x0, x_t, torch.ones(B, dtype=torch.long))
    nll = -log_p.gather(-1, x0[..., None])[..., 0]
    assert torch.allclose(kl, (nll * (x_t == K)).mean(-1), atol=1e-5)


def test_vlb_perfect_predictor_is_zero():
    T, K, B, L = 10, 6, 3, 16
    sched = AbsorbingSchedule(T, mask_id=K)
    g = torch.Generator().manual_seed(4)
    x0 = torch.randint(0, K, (B, L), generator=g)
    for t_val in [1, 4, T]:
        t = torch.full((B,), t_val)
        x_t = sched.add_noise(x0, t, generator=g)
        kl = sched.vlb_loss(near_one_hot_log_p(x0, K), x0, x_t, t)
        assert (kl.abs() < 1e-4).all(), (t_val, kl)


def test_training_loss_at_t_T_vlb_and_aux_equal_the_cross_entropy():
    # at t = T everything is masked: T * KL_T = -log p(x0) per position, and aux is its mean
    cfg = DiffusionConfig(vocab_size=6, seq_len=5, num_timesteps=8, **TINY)
    torch.manual_seed(0)
    model = VQDiffusion(cfg).eval()
    x0 = torch.randint(0, 6, (3, 5))
    t = torch.full((3,), 8)
    out = model.training_loss(x0, t=t)
    logits = model.denoiser(torch.full_like(x0, 6), t)
    ce = F.cross_entropy(logits.reshape(-1, 6), x0.reshape(-1))
    assert out["aux"].item() == pytest.approx(ce.item(), rel=1e-5)
    assert out["vlb"].item() == pytest.approx(ce.item(), rel=1e-4)
    total = out["vlb"].item() + cfg.lambda_aux * out["aux"].item()
    assert out["loss"].item() == pytest.approx(total, rel=1e-6)


def test_training_loss_equals_the_bound_computed_from_the_full_posteriors():
    # training_loss runs the head on the masked positions only and uses KL = nll / t there;
    # the general bound (schedule.vlb_loss over all positions' (K+1)-way posteriors) from
    # the same draws must give the same vlb and aux, at every t mixed in one batch
    T, K, B, L = 12, 9, 6, 20
    cfg = DiffusionConfig(vocab_size=K, seq_len=L, num_timesteps=T, **TINY)
    torch.manual_seed(1)
    model = VQDiffusion(cfg).eval()
    x0 = torch.randint(0, K, (B, L))
    cond = torch.randn(B, 4)
    t = torch.tensor([1, 2, 3, 6, 11, 12])
    out = model.training_loss(x0, cond, t=t, generator=torch.Generator().manual_seed(5))
    x_t = model.schedule.add_noise(x0, t, torch.Generator().manual_seed(5))
    log_p = model.log_p_x0(x_t, t, cond)
    vlb = T * model.schedule.vlb_loss(log_p, x0, x_t, t).mean()
    masked = x_t == K
    nll = -log_p.gather(-1, x0[..., None])[..., 0]
    assert 0 < masked.sum() < B * L
    assert out["vlb"].item() == pytest.approx(vlb.item(), rel=1e-5)
    assert out["aux"].item() == pytest.approx((nll[masked].mean()).item(), rel=1e-5)


def test_training_loss_backward_and_condition_drop():
    cfg = DiffusionConfig(vocab_size=6, seq_len=5, num_timesteps=8, cond_drop_prob=0.5, **TINY)
    torch.manual_seed(0)
    model = VQDiffusion(cfg).train()
    x0 = torch.randint(0, 6, (4, 5))
    out = model.training_loss(x0, torch.randn(4, 3, 4), generator=torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) and v.dim() == 0 for v in out.values())
    out["loss"].backward()
    assert model.denoiser.null_cond.grad is not None and model.denoiser.cond_proj.weight.grad is not None


# 4. never predicts the mask; timesteps ----------------------------------------------------

def test_head_has_K_outputs_and_null_condition_paths_agree():
    cfg = DiffusionConfig(vocab_size=9, seq_len=6, num_timesteps=10, **TINY)
    torch.manual_seed(0)
    net = VQDiffusion(cfg).eval().denoiser
    assert net.head.out_features == 9 and net.tok_emb.num_embeddings == 10
    assert net.null_cond.shape == (1, 1, 32)
    x_t = torch.randint(0, 10, (2, 6))
    t = torch.tensor([3, 10])
    cond = torch.randn(2, 4)
    assert net(x_t, t, cond).shape == (2, 6, 9)
    assert torch.allclose(net(x_t, t, cond), net(x_t, t, cond[:, None]), atol=1e-6)
    tokens = torch.randn(2, 3, 4)
    both = net(x_t, t, tokens, drop=torch.tensor([True, False]))
    assert torch.allclose(both[0], net(x_t, t, None)[0], atol=1e-5)
    assert torch.allclose(both[1], net(x_t, t, tokens)[1], atol=1e-5)
    assert not torch.allclose(net(x_t, t, tokens)[0], net(x_t, t, None)[0], atol=1e-5)


def test_set_timesteps():
    sched = AbsorbingSchedule(100, mask_id=4)
    assert sched.set_timesteps(10) == [100, 90, 80, 70, 60, 50, 40, 30, 20, 10]
    assert sched.timesteps == [100, 90, 80, 70, 60, 50, 40, 30, 20, 10]
    assert sched.set_timesteps(100) == list(range(100, 0, -1))
    short = AbsorbingSchedule(10, mask_id=4).set_timesteps(3)
    assert short == [10, 7, 3]
    for n in [1, 6, 33, 99]:
        ts = sched.set_timesteps(n)
        assert len(ts) == n and ts[0] == 100 and ts[-1] > 0 and all(a > b for a, b in zip(ts, ts[1:]))
    for bad in [0, 101]:
        with pytest.raises(ValueError):
            sched.set_timesteps(bad)


def test_step_unmasks_everything_at_s0_and_keeps_unmasked():
    K = 5
    sched = AbsorbingSchedule(10, mask_id=K)
    g = torch.Generator().manual_seed(0)
    x_t = torch.randint(0, K + 1, (4, 50), generator=g)
    x_t[:, :25] = K
    log_p = F.log_softmax(torch.randn(4, 50, K, generator=g), -1)
    x_s = sched.step(log_p, 3, 0, x_t, generator=g)
    assert (x_s < K).all()
    kept = x_t != K
    assert torch.equal(x_s[kept], x_t[kept])
    # from t = T to s = T - 1 about 1/T of the masks resolve
    x_T = torch.full((8, 500), K)
    frac = (sched.step(log_p[:1, :1].expand(8, 500, K), 10, 9, x_T, generator=g) != K).float().mean().item()
    assert abs(frac - 0.1) < 5 * math.sqrt(0.09 / 4000)


def _gumbel_draw(log_post: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """The sampler before the two-step draw: Gumbel-max over all K + 1 posterior classes."""
    u = torch.rand(log_post.shape, generator=g)
    return (log_post - torch.log(-torch.log(u.clamp(min=1e-20)))).argmax(-1)


@pytest.mark.parametrize("t, s", [(10, 7), (4, 1), (3, 0)])
def test_two_step_draw_has_the_posterior_distribution_chi_square(t, s):
    """Each masked position's x_s, drawn 40,000 times, against the exact posterior (a
    goodness-of-fit test) and against the Gumbel draw it replaced (a two-sample test), with
    a truncated class that must never come out."""
    from scipy.stats import chi2_contingency, chisquare
    K, n = 5, 40_000
    sched = AbsorbingSchedule(10, mask_id=K)
    log_p = truncate_log_probs(torch.log(torch.tensor([0.45, 0.3, 0.15, 0.08, 0.02])), 0.97)[None].expand(n, K)
    x_t = torch.full((n,), K)
    exact = sched.posterior_log_probs(log_p[None], x_t[None], torch.tensor([t]), torch.tensor([s]))[0, 0].exp()
    new = sched.draw_masked(log_p, t, s, torch.Generator().manual_seed(1))
    old = _gumbel_draw(sched.posterior_log_probs(log_p[None], x_t[None], torch.tensor([t]), torch.tensor([s]))[0],
                       torch.Generator().manual_seed(2))
    counts_new = torch.bincount(new, minlength=K + 1).double()
    counts_old = torch.bincount(old, minlength=K + 1).double()
    assert counts_new[4] == 0  # truncated away (r = 0.97 keeps the first four classes)
    live = (exact > 1e-12).nonzero()[:, 0]
    assert set(new.unique().tolist()) <= set(live.tolist())
    expected = exact[live].double() / exact[live].double().sum() * float(counts_new[live].sum())
    assert chisquare(counts_new[live].numpy(), expected.numpy()).pvalue > 1e-3
    table = torch.stack([counts_new[live], counts_old[live]]).numpy()
    assert chi2_contingency(table).pvalue > 1e-3
    if s == 0:
        assert counts_new[K] == 0  # nothing stays masked at the last step


def test_two_step_draw_never_gives_a_truncated_class_even_at_u_zero(monkeypatch):
    """Truncated classes before the kept ones (ids 0, 1) and a uniform of exactly 0: the
    draw is still a kept class (a CDF searched for the first class reaching the target)."""
    import img2cadseq.models.diffusion as diffusion
    K = 5
    sched = AbsorbingSchedule(10, mask_id=K)
    log_p = truncate_log_probs(torch.log(torch.tensor([0.01, 0.02, 0.6, 0.27, 0.1])), 0.9)[None].expand(64, K)
    for u, kept in ((0.0, 4), (1.0 - 2 ** -24, 2)):  # the two ends of the CDF: the last and first kept class
        monkeypatch.setattr(diffusion, "_uniform", lambda shape, g, device, u=u: torch.full(shape, u))
        assert sched.draw_masked(log_p, 3, 0).tolist() == [kept] * 64, u


def test_a_diffusion_export_from_before_the_layouts_warm_starts(tmp_path):
    """An export whose config predates cond_layout / cond_points / point_frequencies is
    the same model as one with their defaults: init_from accepts it."""
    import dataclasses
    from img2cadseq.config import ConfigError
    from img2cadseq.plainfile import save_plain
    from img2cadseq.train.diffusion_stage import check_init
    cfg = DiffusionConfig(vocab_size=9, seq_len=6, **TINY)
    old = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("cond_layout", "cond_points",
                                                                         "point_frequencies")}
    save_plain({"kind": "diffusion", "config": old, "state_dict": VQDiffusion(cfg).state_dict()}, tmp_path / "m.pt")
    assert check_init(str(tmp_path / "m.pt"), cfg) == str((tmp_path / "m.pt").resolve())
    with pytest.raises(ConfigError, match="cond_layout"):
        check_init(str(tmp_path / "m.pt"), dataclasses.replace(cfg, cond_layout="points+z", cond_points=4))


def test_two_step_draw_keeps_each_request_stream_apart():
    sched = AbsorbingSchedule(10, mask_id=6)
    log_p = F.log_softmax(torch.randn(5, 6, generator=torch.Generator().manual_seed(0)), -1)
    alone = [sched.draw_masked(log_p[:2], 5, 2, torch.Generator().manual_seed(3)),
             sched.draw_masked(log_p[2:], 5, 2, torch.Generator().manual_seed(4))]
    together = sched.draw_masked(log_p, 5, 2, [(torch.Generator().manual_seed(3), 2),
                                               (torch.Generator().manual_seed(4), 3)])
    assert torch.equal(together, torch.cat(alone))


def test_sampling_with_fewer_steps_gives_valid_tokens_deterministically():
    cfg = DiffusionConfig(vocab_size=7, seq_len=9, num_timesteps=100, **TINY)
    torch.manual_seed(0)
    model = VQDiffusion(cfg).eval()
    s1 = model.sample(5, steps=10, generator=torch.Generator().manual_seed(7))
    s2 = model.sample(5, steps=10, generator=torch.Generator().manual_seed(7))
    assert model.schedule.timesteps == list(range(100, 0, -10))
    assert s1.shape == (5, 9) and s1.dtype == torch.long
    assert ((s1 >= 0) & (s1 < 7)).all()
    assert torch.equal(s1, s2)


# 5. overfit two sequences ---------------------------------------------------------------

def test_tiny_model_overfits_two_sequences_unconditionally():
    # T = 50: fewer positions resolve in the same step, where a bidirectional denoiser can only
    # draw them independently (the sequences' tokens mix); seeds 0-2 all give 0.92-0.94 here
    cfg = DiffusionConfig(vocab_size=8, seq_len=8, num_timesteps=50, **TINY)
    torch.manual_seed(0)
    model = VQDiffusion(cfg)
    seqs = torch.tensor([SEQ_A, SEQ_B])
    history = train(model, seqs, steps=300)
    first, last = sum(history[:5]) / 5, sum(history[-20:]) / 20
    assert last < 0.2 * first, (first, last)
    samples = model.sample(64, generator=torch.Generator().manual_seed(1))
    rate, hit = match_rate(samples, seqs)
    assert rate >= 0.8, samples
    assert hit[:, 0].any() and hit[:, 1].any()     # both modes are generated


# 6. guidance and truncation -------------------------------------------------------------

def test_truncation_keeps_the_top_mass_and_renormalises():
    log_p = torch.tensor([0.5, 0.3, 0.15, 0.05]).log()
    assert torch.allclose(truncate_log_probs(log_p, 1.0).exp(), log_p.exp())
    assert torch.allclose(truncate_log_probs(log_p, 0.7).exp(), torch.tensor([0.625, 0.375, 0, 0]), atol=1e-6)
    assert torch.allclose(truncate_log_probs(log_p, 0.8).exp(), torch.tensor([0.625, 0.375, 0, 0]), atol=1e-6)
    assert torch.allclose(truncate_log_probs(log_p, 0.81).exp(), torch.tensor([0.5, 0.3, 0.15, 0]) / 0.95,
                          atol=1e-6)
    assert torch.allclose(truncate_log_probs(log_p, 0.1).exp(), torch.tensor([1.0, 0, 0, 0]), atol=1e-6)
    shuffled = log_p[[2, 0, 3, 1]]
    expect = torch.tensor([0, 0.625, 0, 0.375])
    assert torch.allclose(truncate_log_probs(shuffled, 0.7).exp(), expect, atol=1e-6)
    with pytest.raises(ValueError):
        truncate_log_probs(log_p, 0.0)


def test_guidance_formula():
    g = torch.Generator().manual_seed(0)
    c = F.log_softmax(torch.randn(3, 5, generator=g), -1)
    u = F.log_softmax(torch.randn(3, 5, generator=g), -1)
    assert torch.allclose(guided_log_probs(c, u, 1.0), c, atol=1e-6)
    assert torch.allclose(guided_log_probs(c, u, 0.0), u, atol=1e-6)
    assert torch.allclose(guided_log_probs(c, u, 3.0), F.log_softmax(u + 3 * (c - u), -1), atol=1e-6)
    assert torch.allclose(guided_log_probs(c, u, 3.0).exp().sum(-1), torch.ones(3), atol=1e-6)


@pytest.fixture(scope="module", params=["one token", "4 tokens + adaLN"])
def conditional_model(request):
    """Tiny model where condition e_0 -> SEQ_A and e_1 -> SEQ_B, trained with condition
    dropout; the condition as one cross-attention token, or split into 4 and in adaLN."""
    extra = {} if request.param == "one token" else {"cond_tokens": 4, "cond_adaln": True}
    cfg = DiffusionConfig(vocab_size=8, seq_len=8, num_timesteps=20, cond_drop_prob=0.2, **TINY, **extra)
    torch.manual_seed(0)
    model = VQDiffusion(cfg)
    seqs = torch.tensor([SEQ_A, SEQ_B])
    conds = torch.eye(2, 4)
    train(model, seqs, conds if extra else conds[:, None, :], steps=300)
    return model, seqs, conds


def test_condition_tokens_and_adaln():
    cfg = DiffusionConfig(vocab_size=9, seq_len=6, num_timesteps=10, cond_tokens=3, cond_adaln=True, **TINY)
    torch.manual_seed(0)
    net = VQDiffusion(cfg).eval().denoiser
    x_t, t = torch.randint(0, 10, (2, 6)), torch.tensor([3, 10])
    cond = torch.randn(2, 4)
    assert net.condition(cond, None, 2).shape == (2, 3, 32)
    both = net(x_t, t, cond, drop=torch.tensor([True, False]))
    assert torch.allclose(both[0], net(x_t, t, None)[0], atol=1e-5)
    assert torch.allclose(both[1], net(x_t, t, cond)[1], atol=1e-5)
    assert not torch.allclose(net(x_t, t, cond), net(x_t, t, cond.flip(0)).flip(0), atol=1e-5)
    # adaLN: the condition reaches the modulation even with every cross-attention output zeroed
    for block in net.blocks:
        torch.nn.init.normal_(block.ada[-1].weight, std=0.1)
        block.xattn.forward = lambda x, c: torch.zeros_like(x)
    assert not torch.allclose(net(x_t, t, cond)[0], net(x_t, t, cond[[1, 0]])[0], atol=1e-5)
    with pytest.raises(ValueError, match="cond_tokens 3 splits one condition vector"):
        net(x_t, t, torch.randn(2, 5, 4))
    with pytest.raises(ValueError, match="cond_tokens"):
        DiffusionConfig(vocab_size=9, seq_len=6, cond_tokens=0)


def test_the_default_condition_layout_is_that_of_older_exports():
    """Exports written before cond_tokens/cond_adaln load with the defaults: the same keys and shapes."""
    net = VQDiffusion(DiffusionConfig(vocab_size=9, seq_len=6, num_timesteps=10, **TINY)).denoiser
    keys = {k: tuple(v.shape) for k, v in net.state_dict().items() if "cond" in k}
    assert keys == {"cond_proj.weight": (32, 4), "cond_proj.bias": (32,), "null_cond": (1, 1, 32)}


def _two_clouds(P=6):
    """Two point sets told apart only by their shape: a line along x, and one along z."""
    s = torch.linspace(-0.5, 0.5, P)
    line_x = torch.stack([s, torch.zeros(P), torch.zeros(P)], -1)
    return torch.stack([line_x, line_x[:, [2, 1, 0]]])


@pytest.mark.parametrize("layout", ["points", "points+z"])
def test_point_tokens_alone_steer_the_samples(layout):
    """e.g. points+z with the SAME z_P for both sequences: only the point tokens say which."""
    cfg = DiffusionConfig(vocab_size=8, seq_len=8, num_timesteps=20, cond_drop_prob=0.2, cond_layout=layout,
                          cond_points=6, **TINY)
    torch.manual_seed(0)
    model = VQDiffusion(cfg)
    seqs = torch.tensor([SEQ_A, SEQ_B])
    conds = pack_condition(cfg, torch.ones(2, 4), _two_clouds())
    assert conds.shape == (2, cfg.cond_width) == (2, (4 if layout == "points+z" else 0) + 18)
    train(model, seqs, conds, steps=300)
    g = torch.Generator().manual_seed(2)
    for i in range(2):
        samples = model.sample(16, cond=conds[i:i + 1], generator=g)
        assert (samples == seqs[i]).all(-1).float().mean().item() >= 0.7, (layout, i)
    # the tokens are a set: the same points in another order condition alike
    shuffled = pack_condition(cfg, torch.ones(2, 4), _two_clouds()[:, torch.randperm(6)])
    net, x_t, t = model.denoiser, torch.full((2, 8), 8), torch.tensor([20, 20])
    assert torch.allclose(net(x_t, t, conds), net(x_t, t, shuffled), atol=1e-5)


def test_condition_layouts_pack_check_and_keep_their_parameters():
    with pytest.raises(ValueError, match="cond_layout"):
        DiffusionConfig(vocab_size=9, seq_len=6, cond_layout="image")
    cfg = DiffusionConfig(vocab_size=9, seq_len=6, cond_layout="points", cond_points=6, **TINY)
    with pytest.raises(ValueError, match=r"takes \(6, 3\) points"):
        pack_condition(cfg, torch.zeros(1, 4), torch.zeros(1, 5, 3))
    net = VQDiffusion(cfg).denoiser
    assert net.cond_proj is None and net.point_tokens is not None  # no unreached z_P projection (DDP)
    with pytest.raises(ValueError, match="22 features, layout .points. takes 18"):
        net.condition(torch.zeros(2, 4 + 18), None, 2)
    assert net.condition(pack_condition(cfg, torch.zeros(2, 4), _two_clouds()), None, 2).shape == (2, 6, 32)


@pytest.mark.parametrize("guidance_scale", [1.0, 3.0])
def test_conditional_sampling_follows_the_condition(conditional_model, guidance_scale):
    model, seqs, conds = conditional_model
    g = torch.Generator().manual_seed(2)
    for i in range(2):
        cond = conds[i:i + 1]               # (1, cond_dim): broadcast to n
        samples = model.sample(32, cond=cond, guidance_scale=guidance_scale, generator=g)
        right = (samples == seqs[i]).all(-1).float().mean().item()
        wrong = (samples == seqs[1 - i]).all(-1).float().mean().item()
        assert right >= 0.7 and wrong <= 0.1, (i, guidance_scale, right, wrong)


def test_truncation_guidance_and_temperature_give_valid_tokens(conditional_model):
    model, seqs, conds = conditional_model
    g = torch.Generator().manual_seed(3)
    cond = conds[[0, 1, 0, 1]][:, None, :]           # (4, 1, cond_dim)
    samples = model.sample(4, cond=cond, steps=5, truncation=0.5, guidance_scale=2.0, temperature=0.7,
                           generator=g)
    assert samples.shape == (4, 8) and ((samples >= 0) & (samples < 8)).all()
    # r small keeps only the argmax: a sharp, well-trained model reproduces its sequences
    samples = model.sample(4, cond=cond, truncation=0.01, generator=g)
    assert torch.equal(samples, seqs[[0, 1, 0, 1]])
    with pytest.raises(ValueError):
        model.sample(3, cond=cond)


def test_bf16_autocast_loss_and_sampling_are_finite():
    cfg = DiffusionConfig(vocab_size=6, seq_len=5, num_timesteps=10, **TINY)
    torch.manual_seed(0)
    model = VQDiffusion(cfg)
    x0 = torch.randint(0, 6, (4, 5))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model.training_loss(x0, torch.randn(4, 4), generator=torch.Generator().manual_seed(0))
        samples = model.eval().sample(3, cond=torch.randn(3, 4), guidance_scale=2.0, steps=4)
    assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in out.values())
    out["loss"].backward()
    assert ((samples >= 0) & (samples < 6)).all()


@pytest.mark.parametrize("guidance_scale", [1.0, 2.0])
def test_rows_of_several_requests_sampled_together_get_what_each_gets_alone(guidance_scale):
    """The server batches the candidates of several requests into one sampler call, each
    request drawing from its own generator: every request must get its solo tokens."""
    torch.manual_seed(0)
    model = VQDiffusion(DiffusionConfig(vocab_size=7, seq_len=9, num_timesteps=20, **TINY)).eval()
    conds = [torch.randn(1, 4), torch.randn(1, 4), torch.randn(1, 4)]
    ks, seeds = [3, 1, 2], [5, 9, 5]
    alone = [model.sample(k, cond=c.expand(k, -1), steps=10, guidance_scale=guidance_scale,
                          generator=torch.Generator().manual_seed(s)) for c, k, s in zip(conds, ks, seeds)]
    streams = [(torch.Generator().manual_seed(s), k) for k, s in zip(ks, seeds)]
    together = model.sample(sum(ks), cond=torch.cat([c.expand(k, -1) for c, k in zip(conds, ks)]), steps=10,
                            guidance_scale=guidance_scale, generator=streams)
    assert torch.equal(together, torch.cat(alone))
    with pytest.raises(ValueError, match="cover 5 rows, expected 6"):
        model.sample(6, cond=torch.randn(6, 4), steps=2, generator=[(torch.Generator(), 5)])


def test_truncation_through_the_top_classes_equals_the_full_sort():
    """truncate_log_probs looks at the top 64 classes first: the same classes must be kept
    as by sorting all of them, for peaked rows (covered) and flat ones (the fallback)."""
    g = torch.Generator().manual_seed(0)
    peaked = F.log_softmax(torch.randn(6, 9, 500, generator=g) * 4.0, dim=-1)
    flat = F.log_softmax(torch.randn(2, 9, 500, generator=g) * 0.01, dim=-1)
    log_p = torch.cat([peaked, flat])
    for r in (0.3, 0.8, 0.99):
        sorted_log_p, order = log_p.sort(dim=-1, descending=True)
        before = sorted_log_p.exp().cumsum(-1) - sorted_log_p.exp()
        keep_sorted = before < r
        keep_sorted[..., 0] = True
        expected = torch.zeros_like(keep_sorted).scatter(-1, order, keep_sorted)
        got = truncate_log_probs(log_p, r) > -50.0  # dropped classes sit at LOG_ZERO (-70)
        assert torch.equal(got, expected), r
    assert (truncate_log_probs(flat, 0.8) > -50.0).sum(-1).min() > 64  # the flat rows really fell back
