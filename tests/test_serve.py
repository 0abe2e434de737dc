"""The serving endpoint on a real local Ray Serve (started and shut down here), over
HTTP, on the tiny trained run of the main job (`demo_run`, shared with test_run_all)."""
import concurrent.futures as cf
import io
import json
import os
import time

from pathlib import Path

import numpy as np
import pytest
import requests
import trimesh

from img2cadseq.ray_session import free_port

pytestmark = pytest.mark.slow

HANG_SEED = 4242  # serve.work's test hook: candidate 0 of a request with this seed hangs
COMPILE_TIMEOUT_S = 4
FIT_BUDGET_S = 60.0


@pytest.fixture(scope="module")
def server(ray_local, demo_run, tmp_path_factory):
    from ray import serve

    from serve.app import build_app
    from serve.settings import read_config
    run, _ = demo_run
    args = read_config()[1]["args"]
    args = {**args, "run": str(run),
            "results": {"dir": str(tmp_path_factory.mktemp("results")), "max_age_s": 3600, "max_bytes": 10 ** 9},
            # a fit stopped by its time budget on a loaded machine would differ from the CLI's: FIT_BUDGET_S is
            # far above a fit of a tiny part, so both finish their rounds
            "sampler": {**args["sampler"], "compile_timeout_s": COMPILE_TIMEOUT_S, "fit_budget_s": FIT_BUDGET_S},
            # max_inflight as shipped (32): the full-queue test's admitted requests all finish inside
            # request_timeout_s (else the server's own 503, "not finished in ... s") on a loaded machine
            "limits": {**args["limits"], "request_timeout_s": 180,
                       "max_inflight": 32, "max_upload_bytes": 2_000_000, "max_body_bytes": 8_000_000}}
    # one torch thread in every model replica, as the CLI run they are compared with (float sums differ with the
    # thread count, at 1e-7 in a predicted cloud, and a fit can carry that on)
    args["deployments"] = {**args["deployments"],
                           "PredictClouds": {**args["deployments"]["PredictClouds"], "torch_threads": 1},
                           "Sampler": {**args["deployments"]["Sampler"], "torch_threads": 1},
                           "CompileRank": {**args["deployments"]["CompileRank"],
                                           "env": {"IMG2CADSEQ_TEST_HANG_SEED": str(HANG_SEED)}}}
    port = free_port(18000, 18999)
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    serve.run(build_app(args), name="img2cadseq", route_prefix="/")
    url = f"http://127.0.0.1:{port}"
    yield url, run
    serve.shutdown()


def _retrieved(run) -> int:
    """The training parts the chain adds to each request's candidates (the product's
    default, `ReconstructOptions.retrieved`, at most the run's library)."""
    from img2cadseq.pipeline.options import ReconstructOptions
    from img2cadseq.runs.retrieval import load_retrieval_library
    library = load_retrieval_library(run)
    return min(ReconstructOptions().retrieved, len(library)) if library else 0


def _render(run, view=1, index=0) -> bytes:
    from PIL import Image

    from img2cadseq.data.datasets import ImagePointDataset
    item = ImagePointDataset(run / "data", view=view)[index]
    buf = io.BytesIO()
    Image.fromarray((item["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def _post(url, content=b"", name="part.png", timeout=120, **fields):
    files = {"file": (name, content, "application/octet-stream")}
    return requests.post(f"{url}/v1/reconstruct", files=files, data={k: str(v) for k, v in fields.items()},
                         timeout=timeout)


def test_health_and_model(server):
    url, run = server
    assert requests.get(f"{url}/healthz", timeout=10).json()["status"] == "ok"
    info = requests.get(f"{url}/v1/model", timeout=30).json()
    assert info["run"] == str(run.resolve()) and info["profile"] == "tiny" and info["name"] == run.name
    assert {"diffusion", "align", "image2points"} <= set(info["stages"]) and info["versions"]["ray"] == "2.61.0"
    assert info["stages"]["diffusion"]["condition"] == "points"


def _comparable(name: str, content: bytes):
    """A result file as the CLI and the server must both have written it: a STEP without
    its header's time stamp, a report without the seconds its fit took (JSON: parsed)."""
    if name.endswith(".step"):
        return b"\n".join(line for line in content.splitlines() if not line.startswith(b"FILE_NAME"))
    if name.endswith("report.json"):
        def drop(v):
            if isinstance(v, dict):
                return {k: drop(x) for k, x in v.items() if k != "seconds"}
            return [drop(x) for x in v] if isinstance(v, list) else v
        return drop(json.loads(content))
    return json.loads(content) if name.endswith(".json") else content


def test_one_image_gives_the_clis_files_and_a_valid_step(server, tmp_path):
    """The command line and the server run the one chain (pipeline.chain): for the same
    image, seed and options they write the same files, byte for byte (a STEP's time stamp
    and the fit's seconds aside)."""
    import subprocess
    import sys

    from img2cadseq.pipeline.outputs import RESULT_FILES
    url, run = server
    from img2cadseq.cad import kernel
    png = _render(run)
    r = _post(url, png, candidates=8, seed=0, steps=20)
    assert r.status_code == 200, r.text
    body = r.json()
    extra = _retrieved(run)
    assert extra > 0  # the demo run's align stage wrote its library: the served chain retrieves too
    assert body["input"] == "image" and len(body["candidates"]) == 8 + extra
    assert [c["rank"] for c in body["candidates"]] == list(range(8 + extra))
    assert sorted(c["sample"] for c in body["candidates"] if c.get("retrieved")) == list(range(8, 8 + extra))
    (tmp_path / "in.png").write_bytes(png)
    (tmp_path / "options.json").write_text(json.dumps({"fit_budget_s": FIT_BUDGET_S}))
    cli = subprocess.run([sys.executable, "-m", "img2cadseq", "reconstruct", str(tmp_path / "in.png"), "--checkpoint",
                          str(run), "-o", str(tmp_path / "cli" / "model.step"), "--candidates", "8", "--steps", "20",
                          "--seed", "0", "--config", str(tmp_path / "options.json")], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert cli.returncode == 0, cli.stderr[-2000:]
    report = json.loads((tmp_path / "cli" / "model.report.json").read_text())
    assert [(c["sample"], c["valid"], c["chamfer"]) for c in report["candidates"]] == \
        [(c["sample"], c["valid"], c["chamfer"]) for c in body["candidates"]]
    served = {Path(u).name: u for u in body["files"].values()}
    for ext in RESULT_FILES:
        name = f"model.{ext}"
        got = requests.get(url + served[name], timeout=30)
        assert got.status_code == 200, name
        assert _comparable(name, got.content) == _comparable(name, (tmp_path / "cli" / name).read_bytes()), name
    assert body["best"] is not None and body["variables"] == report["best"]["variables"]
    step = requests.get(url + body["files"]["step"], timeout=30)
    assert step.status_code == 200 and step.content.startswith(b"ISO-10303-21")
    (tmp_path / "best.step").write_bytes(step.content)
    assert kernel.solid_info(kernel.read_step(tmp_path / "best.step")).valid
    for key in ("json", "cadquery", "preview", "sheet", "mesh", "glb", "input", "points", "variables", "report"):
        got = requests.get(url + body["files"][key], timeout=30)
        assert got.status_code == 200 and len(got.content) > 50, key
    # the 3D view's glTF of the best and of every valid candidate: the part and the cloud as points
    for glb in [body["files"]["glb"]] + [c["glb"] for c in body["candidates"] if c["valid"]]:
        scene = trimesh.load(io.BytesIO(requests.get(url + glb, timeout=30).content), file_type="glb")
        kinds = sorted(type(g).__name__ for g in scene.geometry.values())
        assert kinds == ["PointCloud", "Trimesh"], (glb, kinds)
    assert body["variables"] and all(set(v) == {"name", "value", "unit", "kind", "where", "text"} for v in body["variables"])
    # the cloud the model saw, in the STEP's frame (1 unit = 100 mm for an image), and how the image was framed
    (tmp_path / "points.ply").write_bytes(requests.get(url + body["files"]["points"], timeout=30).content)
    cloud = np.asarray(trimesh.load(tmp_path / "points.ply").vertices)
    assert cloud.shape[1] == 3 and np.abs(cloud).max() < 100.0 * 2
    assert len(body["framing"]) == 1 and body["framing"][0]["framed"] in (True, False)
    assert "cadquery" in requests.get(url + body["files"]["cadquery"], timeout=30).text
    valid = [c for c in body["candidates"] if c["valid"]]
    assert all(requests.get(url + c["preview"], timeout=30).status_code == 200 for c in valid)


def test_a_results_dimensions_edit_into_a_new_result_and_bad_edits_are_400(server, tmp_path):
    url, run = server
    body = _post(url, _render(run), candidates=8, seed=0, steps=20).json()
    assert body["best"] is not None
    rid, variables = body["id"], body["variables"]
    assert requests.get(f"{url}/v1/results/{rid}/variables", timeout=30).json() == {"id": rid, "variables": variables}
    assert all(v["unit"] == "mm (assumed scale)" for v in variables)  # a photo without size_mm
    extent = next(v for v in variables if v["kind"] == "extent")
    step_before = requests.get(url + body["files"]["step"], timeout=30).content
    new = round(extent["value"] * 1.25, 4)
    r = requests.post(f"{url}/v1/results/{rid}/edit", json={"variables": {extent["name"]: new}}, timeout=60)
    assert r.status_code == 200, r.text
    edited = r.json()
    assert edited["id"] != rid and edited["parent"] == rid and edited["edited"] == {extent["name"]: new}
    assert new in [v["value"] for v in edited["variables"] if v["kind"] == "extent"]
    (tmp_path / "edited.step").write_bytes(requests.get(url + edited["files"]["step"], timeout=30).content)
    from img2cadseq.cad import kernel
    assert kernel.solid_info(kernel.read_step(tmp_path / "edited.step")).valid
    assert requests.get(url + edited["files"]["glb"], timeout=30).content[:4] == b"glTF"
    assert f"{extent['name']} = {new!r}" in requests.get(url + edited["files"]["cadquery"], timeout=30).text
    # the result edited is untouched
    assert requests.get(url + body["files"]["step"], timeout=30).content == step_before
    assert requests.get(f"{url}/v1/results/{rid}/variables", timeout=30).json()["variables"] == variables
    name = variables[0]["name"]
    too_many = {f"v{i}": 1.0 for i in range(len(variables) + 1)}
    bad = {"unknown variable 'r_99'": {"variables": {"r_99": 1.0}},
           f"{name}: expected a number, got 'abc'": {"variables": {name: "abc"}},
           f"{extent['name']}: an extent must be positive": {"variables": {extent["name"]: -1}},
           f"{len(too_many)} variables given": {"variables": too_many},
           "give the new values": {"variables": {}},
           "and nothing else": {"variables": {name: 1.0}, "extra": 1}}
    for message, payload in bad.items():
        r = requests.post(f"{url}/v1/results/{rid}/edit", json=payload, timeout=30)
        assert r.status_code == 400 and message in r.json()["error"], (message, r.text)
    r = requests.post(f"{url}/v1/results/{rid}/edit", data='{"variables": {"%s": NaN}}' % name,
                      headers={"content-type": "application/json"}, timeout=30)
    assert r.status_code == 400 and "expected a finite number" in r.json()["error"], r.text
    r = requests.post(f"{url}/v1/results/{rid}/edit", data="not json", timeout=30)
    assert r.status_code == 400 and "expected a JSON body" in r.json()["error"]
    r = requests.post(f"{url}/v1/results/{'0' * 32}/edit", json={"variables": {name: 1.0}}, timeout=30)
    assert r.status_code == 404 and "no result" in r.json()["error"]


def test_several_views_of_one_part_give_the_clis_fused_candidates(server, tmp_path):
    url, run = server
    from img2cadseq.pipeline.reconstructor import Reconstructor
    from img2cadseq.pipeline.inputs import load_image
    views = [_render(run, view=v) for v in (0, 1, 2)]
    files = [("file", (f"v{v}.png", png, "image/png")) for v, png in enumerate(views)]
    r = requests.post(f"{url}/v1/reconstruct", files=files, data={"candidates": "4", "seed": "5", "steps": "10"},
                      timeout=120)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["views"] == 3 and len(body["candidates"]) == 4 + _retrieved(run)
    for v, png in enumerate(views):
        (tmp_path / f"v{v}.png").write_bytes(png)
    # the server's options and its replicas' one thread: the retrieved parts are valid, so the fit of the two best
    # (run to its end within FIT_BUDGET_S) orders them, as the server's does
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rec = Reconstructor(run, steps=10, fit_candidates=2, compile_timeout_s=COMPILE_TIMEOUT_S, fit_budget_s=FIT_BUDGET_S)
        cli = rec.reconstruct_views([load_image(tmp_path / f"v{v}.png") for v in range(3)], 4, 5)
    finally:
        torch.set_num_threads(threads)
    assert [(c.sample, c.valid) for c in cli.candidates] == [(c["sample"], c["valid"]) for c in body["candidates"]]
    # views are images: a point file among them is refused in one line
    pts = "\n".join(f"{x:.4f} {y:.4f} {z:.4f}" for x, y, z in np.random.default_rng(0).normal(size=(40, 3))).encode()
    mixed = files[:1] + [("file", ("c.xyz", pts, "text/plain"))]
    bad = requests.post(f"{url}/v1/reconstruct", files=mixed, timeout=60)
    assert bad.status_code == 400 and "images only" in bad.json()["error"]
    many = requests.post(f"{url}/v1/reconstruct", files=files * 3, timeout=60)
    assert many.status_code == 400 and "at most 8 views" in many.json()["error"]


def test_size_mm_and_a_point_file(server, tmp_path):
    url, run = server
    from img2cadseq.cad import kernel
    from img2cadseq.data.datasets import PointDataset
    pts = PointDataset(run / "data")[0]["points"].numpy() * 40.0 + 5.0
    text = "\n".join(" ".join(f"{v:.5f}" for v in p) for p in pts).encode()
    r = _post(url, text, name="cloud.xyz", candidates=8, seed=6, steps=10, size_mm=120)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["input"] == "points" and body["format"] == "xyz" and "input" not in body["files"]
    # snapped by default: every valid candidate says what snapping did; the chamfer is the kept program's
    assert body["options"]["snap"] is True
    for c in body["candidates"]:
        assert c["snap"] is None or {"applied", "snaps", "relations", "chamfer_before", "reverted"} <= set(c["snap"])
        if c["valid"] and c.get("fit"):  # the two best are fitted after snapping: the chamfer is the fit's
            assert c["fit"]["chamfer_before"] == (c["snap"]["chamfer_after"] if c["snap"]["applied"]
                                                  else c["snap"]["chamfer_before"])
            assert c["chamfer"] == (c["fit"]["chamfer_after"] if c["fit"]["applied"] else c["fit"]["chamfer_before"])
        elif c["valid"]:
            assert c["chamfer"] == (c["snap"]["chamfer_after"] if c["snap"]["applied"] else c["snap"]["chamfer_before"])
    valid = sum(c["valid"] for c in body["candidates"])
    assert body["options"]["fit"] is True and sum(bool(c.get("fit")) for c in body["candidates"]) == min(2, valid)
    # seed 6 of the tiny demo run gives this cloud 2 valid parts of 8 (measured; seeds 0-9 give 0-2): its STEP is
    # 120 mm long
    assert body["best"] is not None, [c["reason"] for c in body["candidates"]]
    (tmp_path / "p.step").write_bytes(requests.get(url + body["files"]["step"], timeout=30).content)
    lo, hi = np.array(kernel.bounding_box(kernel.read_step(tmp_path / "p.step"))).reshape(2, 3)
    assert (hi - lo).max() == pytest.approx(120.0, rel=1e-3)


def _box_stl(tmp_path, fragment: bool = True) -> bytes:
    """A 40 x 20 x 10 mm box (and a 0.2 mm floating speck that cleaning removes) as binary STL."""
    import trimesh
    mesh = trimesh.creation.box((40.0, 20.0, 10.0))
    if fragment:
        mesh = trimesh.util.concatenate([mesh, trimesh.creation.box((0.2, 0.2, 0.2)).apply_translation((30, 0, 0))])
    mesh.export(tmp_path / "box.stl")
    return (tmp_path / "box.stl").read_bytes()


def test_a_scan_is_cleaned_sampled_and_reconstructed_and_bad_meshes_are_400(server, tmp_path):
    url, run = server
    stl = _box_stl(tmp_path)
    r = _post(url, stl, name="box.stl", candidates=4, seed=2, steps=5)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["input"] == "points" and body["format"] == "stl" and body["units"] == "input units (mm)"
    assert body["scan"]["cleaning"]["small_components"] == 1 and body["scan"]["size_mm"] == pytest.approx(40.0)
    assert body["scan"]["n_points"] == 4096 and len(body["candidates"]) == 4 + _retrieved(run)
    nan_stl = b"solid s\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex nan 0 0\nvertex 0 1 0\nendloop\n" \
              b"endfacet\nendsolid s\n"
    plane = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n" \
            "element face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n" \
            "3 0 1 2\n3 0 2 3\n"
    bad = {"truncated.stl": stl[:-20], "empty.stl": b"solid empty\nendsolid empty\n", "nan.stl": nan_stl,
           "plane.ply": plane.encode()}
    for name, content in bad.items():
        r = _post(url, content, name=name, steps=5)
        assert r.status_code == 400, (name, r.text)
        error = r.json()["error"]
        assert "\n" not in error and name in error, (name, error)
    assert requests.get(f"{url}/healthz", timeout=10).json()["status"] == "ok"


def test_a_batch_keeps_its_order_and_bad_items_do_not_fail_it(server):
    url, run = server
    good = [_render(run, view=v) for v in (0, 1, 2)]
    files = [("files", ("a.png", good[0])), ("files", ("bad1.png", b"this is text, not a picture")),
             ("files", ("b.png", good[1])), ("files", ("bad2.png", good[2][:60])), ("files", ("c.png", good[2]))]
    r = requests.post(f"{url}/v1/reconstruct/batch", files=files, data={"candidates": "2", "steps": "5"}, timeout=300)
    assert r.status_code == 200, r.text
    items = r.json()["items"]
    assert [i["filename"] for i in items] == ["a.png", "bad1.png", "b.png", "bad2.png", "c.png"]
    assert ["error" in i for i in items] == [False, True, False, True, False]
    assert "not a readable point file" in items[1]["error"] and "not a readable image" in items[3]["error"]
    assert all(len(i["candidates"]) == 2 + _retrieved(run) for i in items if "error" not in i)


def _malformed(url, png: bytes):
    """(description, requests.Request) pairs: each must be answered 4xx with a JSON error."""
    big_header = bytes.fromhex("89504e470d0a1a0a0000000d49484452") + (50_000).to_bytes(4, "big") * 2 + \
        bytes.fromhex("0802000000") + b"\x00" * 4
    rq = []
    post = f"{url}/v1/reconstruct"
    rq.append(("empty body", dict(method="POST", url=post, data=b"")))
    rq.append(("json body", dict(method="POST", url=post, json={"file": "x"})))
    rq.append(("not multipart", dict(method="POST", url=post, data=b"abc", headers={"Content-Type": "text/plain"})))
    rq.append(("broken multipart", dict(method="POST", url=post, data=b"--xx\r\nbroken",
                                        headers={"Content-Type": "multipart/form-data; boundary=xx"})))
    rq.append(("truncated png", dict(method="POST", url=post, files={"file": ("t.png", png[:100])})))
    rq.append(("text as png", dict(method="POST", url=post, files={"file": ("t.png", b"hello world\n")})))
    rq.append(("50k x 50k header", dict(method="POST", url=post, files={"file": ("bomb.png", big_header)})))
    rq.append(("wrong field", dict(method="POST", url=post, files={"image": ("a.png", png)})))
    rq.append(("nine views", dict(method="POST", url=post, files=[("file", (f"{i}.png", png)) for i in range(9)])))
    rq.append(("views with a point file", dict(method="POST", url=post, files=[
        ("file", ("a.png", png)), ("file", ("c.xyz", b"0 0 0\n1 2 3\n" * 20))])))
    rq.append(("file as text", dict(method="POST", url=post, data={"file": "just a string"})))
    rq.append(("nan points", dict(method="POST", url=post, files={"file": ("c.xyz", b"0 0 0\n1 nan 1\n" * 20)})))
    rq.append(("oversized body", dict(method="POST", url=post, files={"file": ("big.png", b"\x89PNG" + b"0" * 9_000_000)})))
    rq.append(("oversized file", dict(method="POST", url=post, files={"file": ("big.png", b"\x89PNG" + b"0" * 2_500_000)})))
    rq.append(("batch without files", dict(method="POST", url=f"{url}/v1/reconstruct/batch", files={"file": ("a.png", png)})))
    rq.append(("batch of 65", dict(method="POST", url=f"{url}/v1/reconstruct/batch",
                                   files=[("files", (f"{i}.png", b"x")) for i in range(65)])))
    rq.append(("unknown route", dict(method="GET", url=f"{url}/v1/nothing")))
    rq.append(("wrong method", dict(method="GET", url=post)))
    rq.append(("result traversal", dict(method="GET", url=f"{url}/v1/results/..%2F..%2Fetc/passwd")))
    rq.append(("no such result", dict(method="GET", url=f"{url}/v1/results/{'0' * 32}/model.step")))
    for field, values in {"candidates": ["0", "17", "100000", "-1", "four", "1e3", ""],
                          "steps": ["0", "101", "x", "2.5"], "seed": ["-5", "x", str(2 ** 70)],
                          "size_mm": ["0", "-3", "wide", "inf", "nan", "1e9"], "snap": ["maybe", "2"],
                          "colour": ["red"]}.items():
        for v in values:
            if v == "":
                continue
            rq.append((f"{field}={v}", dict(method="POST", url=post, files={"file": ("a.png", png)}, data={field: v})))
    rng = np.random.default_rng(0)
    kinds = [b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"RIFF\x00\x00\x00\x00WEBP", b"\x93NUMPY", b"ply\n", b"OFF\n", b""]
    while len(rq) < 210:  # random garbage behind each known header, and mutated PNGs
        i = len(rq)
        if i % 2:
            body = kinds[i % len(kinds)] + rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8).tobytes()
        else:
            body = bytearray(png[:int(rng.integers(8, len(png) // 2))])
            for j in rng.integers(8, len(body), 5):
                body[j] = int(rng.integers(0, 256))
            body = bytes(body)
        rq.append((f"garbage {i}", dict(method="POST", url=post, files={"file": (f"g{i}.png", body)})))
    return rq


def test_200_malformed_requests_are_4xx_json_and_the_server_still_answers(server):
    url, run = server
    png = _render(run)
    cases = _malformed(url, png)
    assert len(cases) >= 200
    statuses = {}

    def send(case):
        name, kw = case
        r = requests.request(timeout=60, **kw)
        return name, r.status_code, r.headers.get("content-type", ""), r.text

    with cf.ThreadPoolExecutor(8) as pool:
        for name, status, ctype, text in pool.map(send, cases):
            statuses[name] = status
            assert 400 <= status < 500, (name, status, text[:300])
            assert ctype.startswith("application/json"), (name, ctype)
            message = json.loads(text)["error"]
            assert message and "\n" not in message and "Traceback" not in message, (name, message)
    assert statuses["oversized body"] == 413 and statuses["50k x 50k header"] == 400
    assert statuses["unknown route"] == 404 and statuses["wrong method"] == 405
    r = _post(url, png, candidates=2, steps=5)
    assert r.status_code == 200, r.text


def test_32_concurrent_requests_all_answered(server):
    url, run = server
    png = _render(run)
    with cf.ThreadPoolExecutor(32) as pool:
        results = list(pool.map(lambda i: _post(url, png, candidates=1, steps=5, seed=i, fit="false", timeout=180),
                                range(32)))
    assert [r.status_code for r in results] == [200] * 32, [r.text[:200] for r in results if r.status_code != 200]
    assert len({r.json()["id"] for r in results}) == 32


def test_a_full_queue_is_429_with_retry_after(server):
    url, run = server
    png = _render(run)
    with cf.ThreadPoolExecutor(40) as pool:  # 8 over the server's max_inflight (32)
        results = list(pool.map(lambda i: _post(url, png, candidates=1, steps=5, seed=i, fit="false", timeout=300),
                                range(40)))
    codes = [r.status_code for r in results]
    assert set(codes) <= {200, 429} and codes.count(429) >= 1, codes
    busy = next(r for r in results if r.status_code == 429)
    assert int(busy.headers["Retry-After"]) >= 1 and "busy" in busy.json()["error"]


def test_a_hung_compile_is_killed_and_recorded_as_a_timeout(server):
    url, run = server
    t0 = time.time()
    r = _post(url, _render(run), candidates=3, steps=5, seed=HANG_SEED)
    assert r.status_code == 200, r.text
    cands = {c["sample"]: c for c in r.json()["candidates"]}
    assert not cands[0]["valid"] and cands[0]["reason"].startswith("time limit: candidate 0:"), cands[0]
    assert all(not c["reason"].startswith("time limit") for s, c in cands.items() if s != 0)
    assert time.time() - t0 < 60
    assert _post(url, _render(run), candidates=2, steps=5, seed=1).status_code == 200  # the pool recovered


def test_a_replica_killed_under_load_leaves_no_request_unanswered(server):
    import ray
    url, run = server
    png = _render(run)
    replicas = [a for a in ray.util.list_named_actors(all_namespaces=True)
                if "#Sampler#" in a["name"] or "#CompileRank#" in a["name"]]
    assert replicas

    def one(i):
        try:
            return _post(url, png, candidates=2, steps=5, seed=i, fit="false", timeout=150)
        except requests.Timeout:
            return None

    with cf.ThreadPoolExecutor(12) as pool:
        futures = [pool.submit(one, i) for i in range(24)]
        time.sleep(1.5)
        for a in replicas:
            ray.kill(ray.get_actor(a["name"], namespace=a["namespace"]), no_restart=False)
        results = [f.result() for f in futures]
    assert all(r is not None for r in results), "a request hung"
    for r in results:
        assert r.status_code == 200 or (r.status_code == 503 and int(r.headers["Retry-After"]) >= 1), r.text[:300]
    # Serve replaces the replicas: the endpoint answers again
    deadline = time.time() + 120
    while time.time() < deadline:
        if _post(url, png, candidates=1, steps=5).status_code == 200:
            break
        time.sleep(2)
    else:
        pytest.fail("the endpoint did not recover after the replicas were killed")


def test_the_page_uploads_a_render_shows_candidates_and_downloads_the_step(server, tmp_path):
    import shutil
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    from playwright.sync_api import sync_playwright
    url, run = server
    (tmp_path / "render.png").write_bytes(_render(run))
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(url + "/")
            page.fill("#candidates", "8")  # as the CLI comparison above: a valid best
            page.fill("#seed", "0")
            page.fill("#steps", "20")
            page.set_input_files("#files", str(tmp_path / "render.png"))
            page.click("#submit")
            page.wait_for_selector(".result .cand", timeout=120_000)
            assert page.locator(".result .cand").count() == 8 + _retrieved(run)
            assert page.locator(".result .cand .retrieved").count() == _retrieved(run)  # tagged as training parts
            page.wait_for_function("document.querySelectorAll('.result .cand img').length > 0 &&"
                                   " [...document.querySelectorAll('.result img')].every(i => i.complete)",
                                   timeout=60_000)
            page.screenshot(path=str(tmp_path / "page.png"), full_page=True)
            assert (tmp_path / "page.png").stat().st_size > 10_000
            with page.expect_download(timeout=60_000) as download:
                page.click(".result a.step")
            saved = tmp_path / "from-page.step"
            download.value.save_as(saved)
            assert saved.read_bytes().startswith(b"ISO-10303-21")
            # three views of one part: one result, from the fused cloud
            for v in (0, 2):
                (tmp_path / f"view{v}.png").write_bytes(_render(run, view=v))
            page.fill("#candidates", "2")
            page.set_input_files("#files", [str(tmp_path / n) for n in ("view0.png", "render.png", "view2.png")])
            page.check("#views")
            page.click("#submit")
            page.wait_for_selector("text=input (1 of 3 views)", timeout=120_000)
            assert page.locator(".result").count() == 1 and page.locator(".result .cand").count() == 2 + _retrieved(run)
            # a scan: an STL mesh gives its own result
            page.uncheck("#views")
            _box_stl(tmp_path, fragment=False)
            page.set_input_files("#files", str(tmp_path / "box.stl"))
            page.click("#submit")
            page.wait_for_selector('.result[data-filename="box.stl"] .cand[data-rank]', timeout=120_000)
            assert page.locator('.result[data-filename="box.stl"] .cand[data-rank]').count() == 2 + _retrieved(run)
            assert page.locator('.result[data-filename="box.stl"] >> text=scan (stl, 12 triangles)').count() == 1
        finally:
            browser.close()
