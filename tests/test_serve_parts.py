"""The serving application's parts without a server: upload sniffing, the result
store, settings, and the isolated worker that kills a hung compile."""
import io
import time

import numpy as np
import pytest

from img2cadseq.config import ConfigError
from img2cadseq.isolated import IsolatedWorker, WorkerError, WorkerTimeout
from img2cadseq.config import InputError
from serve.inputs import read_upload, sniff
from serve.results import ResultStore
from serve.settings import parse_settings, read_config


def _png(w=32, h=24, mode="RGB") -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.new(mode, (w, h), "white").save(buf, "PNG")
    return buf.getvalue()


def _png_header(w: int, h: int) -> bytes:
    """A PNG signature and IHDR claiming w x h pixels, then a few bytes of pixel data."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("content,fmt", [
    (_png(), "png"), (b"\xff\xd8\xff\xe0rest", "jpeg"), (b"RIFF\x00\x00\x00\x00WEBPVP8 ", "webp"),
    (b"\x93NUMPY\x01\x00", "npy"), (b"ply\nformat ascii 1.0\n", "ply"), (b"OFF\n3 1 0\n", "off"),
    (b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "obj"), (b"0,0,0\n1,2,3\n", "csv"), (b"# xyz\n0 0 0\n1 2 3\n", "xyz"),
])
def test_the_format_is_judged_by_content(content, fmt):
    assert sniff(content) == fmt


def test_an_image_and_a_point_file_are_read_whatever_their_names():
    up = read_upload(_png(40, 20), "photo.txt")  # a PNG named .txt is still a PNG
    assert up.kind == "image" and up.data.shape == (40, 40, 3) and up.data.dtype == np.uint8
    pts = np.random.default_rng(0).normal(size=(50, 3))
    text = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in pts).encode()
    up = read_upload(text, "cloud.png")  # text named .png is read as what it is: x y z rows
    assert up.kind == "points" and np.allclose(up.data, pts, atol=1e-6)
    buf = io.BytesIO()
    np.save(buf, pts)
    assert np.allclose(read_upload(buf.getvalue(), "c.bin").data, pts)


@pytest.mark.parametrize("content,message", [
    (b"", "empty"),
    (_png()[:40], "not a readable image"),                 # truncated PNG
    (_png_header(50_000, 50_000), "more than the 40,000,000"),  # a decompression bomb's header
    (b"hello, this is not an image\n", "not a readable point file"),
    (b"\x00\x01\x02binary", "no known kind"),
    (b"0 0 0\n1 nan 1\n" * 20, "NaN"),
    (b"1 2 3\n", "at least 16"),
    (b"1 1 1\n" * 30, "every point is the same"),
])
def test_bad_uploads_are_one_line_input_errors_naming_the_file(content, message):
    with pytest.raises(InputError) as e:
        read_upload(content, "mine.png")
    assert message in str(e.value) and "\n" not in str(e.value)
    if content:
        assert "upload" not in str(e.value).split(":")[0]  # the sender's name, not the temporary file's


def test_the_pixel_limit_is_a_setting():
    with pytest.raises(InputError, match="more than the 100 accepted"):
        read_upload(_png(20, 20), "a.png", max_pixels=100)


def test_the_result_store_drops_old_then_oldest_over_size(tmp_path):
    store = ResultStore(tmp_path / "r", max_age_s=100, max_bytes=2500)
    ids = []
    for i in range(4):
        rid, folder = store.new()
        (folder / "model.step").write_bytes(b"x" * 1000)
        import os
        os.utime(folder, (1000 + i, 1000 + i))
        ids.append(rid)
    assert store.path(ids[0], "model.step") is not None
    for bad in ("../x", "model.step/..", ".hidden", "a/b"):
        assert store.path(ids[0], bad) is None
    assert store.path("../../etc", "passwd") is None
    # at t=1101.8 the first two are older than 100 s; the other two fit in 2,500 bytes
    assert store.prune(now=1101.8) == 2
    assert [store.path(r, "model.step") is not None for r in ids] == [False, False, True, True]
    store.max_bytes = 1500
    assert store.prune(now=1103) == 1 and store.path(ids[3], "model.step") is not None


def test_the_shipped_config_parses_and_bad_keys_are_named():
    _, app = read_config()
    settings = parse_settings(app["args"])
    assert settings.run == "" and settings.limits.max_candidates == 16 and settings.sampler.snap is True
    # the served options are the command line's, with its defaults (one set of them: ReconstructOptions)
    from img2cadseq.pipeline.options import ReconstructOptions
    assert settings.sampler == ReconstructOptions() == parse_settings({}).sampler
    opts = settings.deployment("CompileRank").options()
    assert "autoscaling_config" in opts and opts["ray_actor_options"]["num_cpus"] < 1
    total = sum(settings.deployment(n).num_cpus * (settings.deployment(n).num_replicas or 0) for n in
                ("Ingress", "PredictClouds", "Sampler")) + 0.3 * 2
    assert total <= 2  # fits the 2-CPU machine
    for args, message in [({"limits": {"max_candidates": "many"}}, "args.limits.max_candidates: expected an integer"),
                          ({"limits": {"colour": 1}}, "args.limits.colour: unknown key"),
                          ({"deployments": {"Nope": {}}}, "args.deployments.Nope: unknown deployment"),
                          ({"sampler": {"steps": -3}}, "args.sampler: steps must be at least 1"),
                          ({"sampler": {"steps": 500}}, "args.sampler: steps must be between 1 and limits.max_steps"),
                          ({"sampler": {"snap": "yes"}}, "args.sampler: snap: expected true or false"),
                          ({"sampler": {"snap_tolerance": 0}}, "args.sampler: snap_tolerance must be positive"),
                          ({"sampler": {"colour": 1}}, "args.sampler: unknown key 'colour'"),
                          ({"bogus": 1}, "args.bogus: unknown key")]:
        with pytest.raises(ConfigError, match=message):
            parse_settings(args)


def test_the_isolated_worker_kills_a_hung_call_and_replaces_its_process():
    worker = IsolatedWorker()
    try:
        assert worker.call("math:hypot", 3.0, 4.0, timeout=60) == 5.0
        t0 = time.monotonic()
        with pytest.raises(WorkerTimeout, match="no answer in 1 s"):
            worker.call("time:sleep", 600, timeout=1)  # really hangs: only the kill ends it
        assert time.monotonic() - t0 < 15 and worker.restarts == 1
        assert worker.call("math:hypot", 6.0, 8.0, timeout=60) == 10.0  # a fresh process
        with pytest.raises(WorkerError, match="math domain error") as e:
            worker.call("math:sqrt", -1.0, timeout=60)
        assert e.value.type_name == "ValueError"
    finally:
        worker.close()


@pytest.mark.parametrize("args,message", [
    (["--checkpoint", "NO_RUN"], "not a trained run"),
    (["--config", "NO_FILE"], "no such config file"),
    (["--config", "BAD_KEY"], "args.limits.colour: unknown key"),
])
def test_serve_command_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    import subprocess
    import sys
    bad = tmp_path / "bad.yaml"
    bad.write_text("applications:\n  - name: x\n    import_path: serve.app:build_app\n    args:\n"
                   "      limits: {colour: 3}\n")
    args = [{"NO_RUN": str(tmp_path / "no-run"), "NO_FILE": str(tmp_path / "none.yaml"), "BAD_KEY": str(bad)}.get(a, a)
            for a in args]
    r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "serve", *args], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
