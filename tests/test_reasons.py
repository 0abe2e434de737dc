"""The one error language (img2cadseq.reasons): every known failure path a user or an
evaluation row sees gives a reason in plain words ("<kind>: <where>: <what>"), never a
Python exception's name; the exception goes to the log. Real failures, really produced:
garbage tokens through the shipped codebooks, a hung and a crashed child, bad programs
through OpenCascade, a corrupt model file and bad uploads."""
import logging
import math
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest

import shapes
from conftest import main_in_process
from img2cadseq.cad.kernel import HANG_FOR_TESTS
from img2cadseq.cad.program import CADProgram, Line, Loop
from img2cadseq.isolated import IsolatedWorker, WorkerCrashed, process_worker
from img2cadseq.pipeline.chain import CandidateJob, compile_isolated
from img2cadseq.reasons import compose, names_a_python_exception, plain_reason


def _plain(reason: str, kind: str) -> None:
    assert reason.startswith(kind + ":"), reason
    assert not names_a_python_exception(reason) and "\n" not in reason and len(reason) <= 300, reason


def test_the_checker_knows_a_python_exception_from_plain_words():
    assert names_a_python_exception("ZeroDivisionError: float division by zero")
    assert names_a_python_exception("Timeout: img2cadseq.pipeline.candidates:_evaluate_in_child")
    assert names_a_python_exception("ground truth: KeyError: 'entities'")
    assert not names_a_python_exception("self-intersecting profile: loops 1 and 2 of a sketch cross each other")
    assert compose("time limit", "it ran past its time limit", "candidate 3", "retry") == \
        "time limit: candidate 3: it ran past its time limit (retry)"


def test_a_python_error_is_named_in_the_log_and_not_in_the_reason(caplog):
    with caplog.at_level(logging.INFO, logger="img2cadseq"):
        reason = plain_reason(ZeroDivisionError("float division by zero"), "snapping candidate 2")
    _plain(reason, "degenerate geometry")
    assert reason == ("degenerate geometry: snapping candidate 2: a computation on near-degenerate geometry divided "
                      "by zero or overflowed")
    assert "ZeroDivisionError: float division by zero" in caplog.text
    _plain(plain_reason(KeyError("entities"), "the ground truth"), "incomplete data")
    _plain(plain_reason(RuntimeError("Standard_ConstructionError"), "candidate 1"), "kernel failure")
    _plain(plain_reason(type("Odd", (Exception,), {})("?")), "internal error")


def _with_loop(loop):
    return CADProgram((shapes.one_extrude([loop]),))


@pytest.mark.parametrize("program, kind, words", [
    (_with_loop(Loop((Line((0, 0), (0, 0)), Line((0, 0), (1, 0)), Line((1, 0), (0, 0))))), "degenerate curve",
     "zero-length"),
    (_with_loop(Loop((Line((0, 0), (1, 0)), Line((1, 0), (1, 1)), Line((1, 1), (0, 0.5))))), "open loop", "open"),
    (_with_loop(Loop((Line((0, 0), (1, 1)), Line((1, 1), (1, 0)), Line((1, 0), (0, 1)), Line((0, 1), (0, 0))))),
     "self-intersecting profile", "self-intersecting"),
    (CADProgram((shapes.one_extrude([shapes.rect_loop(0, 0, 1, 1)], depth=0.0),)), "zero-depth extrude", "zero"),
    (_with_loop(Loop((Line((0, 0), (math.nan, 0)), Line((math.nan, 0), (0, 0))))), "invalid program", "finite"),
])
def test_a_bad_candidate_says_what_is_wrong_with_it(program, kind, words):
    """Compiled as the chain compiles a candidate, in the isolated child."""
    cand = compile_isolated(process_worker(), CandidateJob(3, [], program, "", None, 0, 256, None), 120.0)
    assert not cand.valid
    _plain(cand.reason, kind)
    assert cand.reason.startswith(f"{kind}: candidate 3: ") and words in cand.reason


def test_a_hung_compile_and_a_crashed_child_are_named_plainly():
    hung = compile_isolated(process_worker(), CandidateJob(0, [], replace(shapes.box(), name=HANG_FOR_TESTS), "",
                                                           None, 0, 256, None), 3.0)
    _plain(hung.reason, "time limit")
    assert hung.reason == "time limit: candidate 0: it ran past its time limit and was stopped"
    worker = IsolatedWorker()
    try:
        with pytest.raises(WorkerCrashed) as e:
            worker.call(os._exit, 3, timeout=60)  # the child dies mid-call, as OCC's native crashes do
        assert plain_reason(e.value, "candidate 5") == \
            "crash: candidate 5: the geometry kernel crashed on it and was restarted"
    finally:
        worker.close()


def test_garbage_tokens_through_the_shipped_codebooks_are_undecodable_in_plain_words():
    import torch

    from img2cadseq.pipeline.chain import CandidateSampler
    from img2cadseq.runs.layout import SHIPPED_RUN
    sampler, _ = CandidateSampler.load(SHIPPED_RUN, torch.device("cpu"))
    layout = sampler.tokenizer.layout
    outside = np.full((2, layout.seq_len), layout.vocab_size + 7)
    programs, reasons = sampler.decode_programs(outside)
    assert programs == [None, None]
    for i, reason in enumerate(reasons):
        _plain(reason, "undecodable tokens")
        assert reason.startswith(f"undecodable tokens: candidate {i}: token {layout.vocab_size + 7} is outside")
    # random tokens decode leniently; whatever stops them, decoding or OpenCascade, is said plainly
    garbage = np.random.default_rng(0).integers(0, layout.vocab_size, (6, layout.seq_len))
    cands = [compile_isolated(sampler.worker, CandidateJob(i, [], p, r, None, 0, 256, None), 120.0)
             for i, (p, r) in enumerate(zip(*sampler.decode_programs(garbage)))]
    assert any(not c.valid for c in cands)
    for c in cands:
        assert c.valid or (c.reason and not names_a_python_exception(c.reason)), c.reason


def test_an_evaluation_row_names_the_ground_truth_plainly():
    from img2cadseq.eval.tasks import pair_metrics
    row = pair_metrics(shapes.box(), '{"entities": {}}', n_points=128, seed=0)
    _plain(row["error"], "unreadable program")
    assert "the ground truth" in row["error"]


def test_a_corrupt_model_file_is_one_line_and_exit_2(tmp_path, capsys):
    from img2cadseq.cli import main
    from img2cadseq.runs.layout import SHIPPED_RUN
    run = tmp_path / "run"
    shutil.copytree(SHIPPED_RUN, run, ignore=shutil.ignore_patterns("eval*", "diagnostics"))
    (run / "image2points" / "model.pt").write_bytes(b"this is not a torch checkpoint" * 10)
    png = tmp_path / "in.png"
    from PIL import Image
    Image.new("RGB", (64, 64), (200, 200, 200)).save(png)
    r = main_in_process(main, ["reconstruct", str(png), "--checkpoint", str(run), "-o", str(tmp_path / "o.step")],
                        capsys)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a readable torch checkpoint" in lines[0] and "image2points" in lines[0], r.stderr
    assert not names_a_python_exception(lines[0]), lines[0]


@pytest.mark.parametrize("content", [b"", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, b"ply\nformat ascii 1.0\nbroken",
                                     b"\x93NUMPY" + b"\x01" * 30, b"1 2\n3 4\n"])
def test_a_bad_upload_is_one_plain_line(content):
    from img2cadseq.config import InputError
    from serve.inputs import read_upload
    with pytest.raises(InputError) as e:
        read_upload(content, "mine.bin")
    message = str(e.value)
    assert message.startswith("mine.bin: ") and "\n" not in message
    assert not names_a_python_exception(message), message
