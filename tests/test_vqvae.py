"""The level VQ-VAEs: quantizer maths, dead-code restarts, the masked skip connection,
the loop-closure loss and the feature codec, on small tensors and generated parts."""
import numpy as np
import pytest
import torch

from img2cadseq.cad.normalize import normalize
from img2cadseq.models.level_sequences import LevelDataset, collate_level, fit_codec, level_sequences
from img2cadseq.encoding.hierarchy import encode_program, loop_closure_residual
from img2cadseq.models.levels import LEVELS, FeatureCodec
from img2cadseq.models.quantizer import QuantizerConfig, VectorQuantizer
from img2cadseq.models.vqvae import LevelVQVAE, VQVAEConfig, loop_closure_loss, reconstruction_counts, train_step
from img2cadseq.synth.families import generate_part


def _programs(n=12):
    out = []
    for i in range(n):
        f = encode_program(normalize(generate_part(i, 0))[0])
        out.append({"eb": f.eb, "sp": f.sp, "sp_block": f.sp_block, "cc": f.cc, "cc_loop": f.cc_loop})
    return out


def _tiny(level, **kw):
    options = dict(width=32, depth=1, heads=2, dropout=0.0, codebook_size=16, code_dim=8) | kw
    return LevelVQVAE(VQVAEConfig(level=level, **options))


def test_quantizer_picks_the_nearest_code_and_has_the_paper_loss():
    vq = VectorQuantizer(QuantizerConfig(codebook_size=3, code_dim=2, commitment=0.25))
    vq.codebook.data = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    vq.initialised.fill_(True)
    z = torch.tensor([[0.9, 0.1], [0.1, 1.8], [-0.2, 0.0]], requires_grad=True)
    z_q, codes, loss = vq(z)
    assert codes.tolist() == [1, 2, 0]
    assert torch.allclose(z_q, vq.codebook[codes])
    d = ((z - vq.codebook[codes]) ** 2).mean()
    assert float(loss.detach()) == pytest.approx(1.25 * float(d.detach()))  # codebook term + 0.25 x commitment
    z_q.sum().backward()  # straight-through: the encoder gets the decoder's gradient unchanged
    assert torch.allclose(z.grad, torch.ones_like(z))


def test_dead_codes_are_restarted_onto_the_data():
    torch.manual_seed(0)
    vq = VectorQuantizer(QuantizerConfig(codebook_size=8, code_dim=2, usage_decay=0.5, dead_threshold=0.1))
    data = torch.randn(64, 2) * 0.01 + torch.tensor([5.0, 5.0])
    vq.train()
    vq(data)  # initialises from the data: all codes near (5, 5)
    vq.codebook.data[3] = torch.tensor([-100.0, -100.0])  # a code nothing maps to
    for _ in range(6):
        vq(data)
    assert float(vq.usage[3]) < 0.1
    assert vq.restart_dead_codes(data) >= 1
    assert torch.linalg.norm(vq.codebook.data[3] - torch.tensor([5.0, 5.0])) < 0.5
    assert 1.0 <= vq.perplexity() <= 8.0


def test_masked_skip_connection_decoder_sees_codes_only_in_eval():
    torch.manual_seed(0)
    programs = _programs(6)
    codec = fit_codec("cc", programs)
    batch = collate_level([LevelDataset("cc", programs, codec)[i] for i in range(4)])
    model = _tiny("cc", skip_keep=1.0)
    model.train()
    model(batch["x"], batch["mask"])  # initialise the codebook from the data
    model.eval()
    out = model(batch["x"], batch["mask"])
    codes = model.codes(batch["x"], batch["mask"])
    cont, logits = model.decode_codes(codes, batch["mask"])
    m = batch["mask"]
    assert torch.allclose(out.cont[m], cont[m], atol=1e-5) and torch.allclose(out.logits[m], logits[m], atol=1e-5)
    # in training with skip_keep=1 every position gets z_e: the output is decode(z_e), not decode(z_q)
    model.train()
    out_skip = model(batch["x"], batch["mask"])
    cont_e, _ = model.decode(out_skip.z_e, batch["mask"])
    assert torch.allclose(out_skip.cont[m], cont_e[m], atol=1e-5)
    assert not torch.allclose(out_skip.cont[m], cont[m], atol=1e-3)


def test_closure_loss_is_zero_on_closed_loops_and_matches_the_residual():
    programs = _programs(8)
    rows, _ = level_sequences("cc", programs)
    codec = fit_codec("cc", programs)
    batch = collate_level([LevelDataset("cc", programs, codec)[i] for i in range(len(rows))])
    raw = codec.to_raw_continuous(batch["cont"].double())
    loss = loop_closure_loss(raw, batch["cls"], batch["mask"], batch["circle"])
    assert float(loss) < 1e-12
    # open every loop by stretching its first curve: the loss is the mean squared residual
    opened = raw.clone()
    opened[:, 0, 3] += 0.1
    loss = loop_closure_loss(opened, batch["cls"], batch["mask"], batch["circle"])
    full = torch.zeros(*batch["mask"].shape, 8, dtype=torch.float64)
    full[..., [0, 1, 2, 3, 4]] = opened
    full[..., 5:8] = torch.nn.functional.one_hot(batch["cls"], 3).double()
    full[~batch["mask"]] = torch.tensor([0.0] * 7 + [1.0], dtype=torch.float64)
    # circles have no sweep from their chord; the reference reads them as zero-sweep arcs too
    expected = loop_closure_residual(full).pow(2).sum(-1).mean()
    assert float(loss) == pytest.approx(float(expected), rel=1e-6)
    assert float(loss) == pytest.approx(0.01, rel=1e-6)


def test_codec_round_trips_raw_rows():
    programs = _programs(6)
    for level in ("eb", "sp", "cc"):
        rows = np.concatenate(level_sequences(level, programs)[0])
        codec = FeatureCodec.fit(LEVELS[level], rows)
        back = codec.decode(*codec.encode(rows))
        assert np.allclose(back, rows, atol=1e-6), level  # float32 network inputs
        again = FeatureCodec.from_state_dict(codec.state_dict())
        assert np.allclose(again.encode(rows)[0], codec.encode(rows)[0])


@pytest.mark.parametrize("level", ["eb", "sp", "cc"])
def test_tiny_vqvae_learns_a_few_programs(level):
    torch.manual_seed(0)
    programs = _programs(10)
    codec = fit_codec(level, programs)
    ds = LevelDataset(level, programs, codec)
    batch = collate_level([ds[i] for i in range(len(ds))])
    model = _tiny(level, codebook_size=64)
    opt = torch.optim.AdamW(model.parameters(), 3e-3)
    first = None
    for step in range(150):
        out, terms = train_step(model, opt, batch, codec)
        first = first if first is not None else float(terms["mse"].detach())
        if step % 50 == 49:
            model.quantizer.restart_dead_codes(out.z_e[batch["mask"]].detach())
    assert float(terms["mse"].detach()) < 0.5 * first
    model.eval()
    counts = reconstruction_counts(model(batch["x"], batch["mask"], batch["groups"]), batch["cont"], batch["cls"],
                                   batch["mask"], codec)
    assert counts["class_correct"] / counts["rows"] > 0.9
