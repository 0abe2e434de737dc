"""The batch-reconstruction endpoint: a FastAPI ingress in front of the chained
deployments of serve/deployments.py.

    POST /v1/reconstruct          multipart `file` (+ candidates, seed, steps, size_mm, snap); several
                                  `file` images: views of one part, fused into one cloud
    POST /v1/reconstruct/batch    multipart `files` (repeated, up to max_batch_files)
    GET  /v1/results/<id>/<name>  model.step | model.json | model.py | model.stl | points.ply |
                                  preview.png | candidates.png | sample_NN.png | input.png
    GET  /v1/model                the run served, each stage's metadata, package versions
    GET  /healthz
    GET  /                        a page to upload photos and download the results

Errors are JSON {"error": "<one line>"}: 4xx for bad input, 429 (Retry-After) when the
queue is full, 503 (Retry-After) when a stage is down or the request ran out of time,
500 only for our own faults. `build_app(args)` is the `import_path` of serve/config.yaml;
`serve_forever` is `img2cadseq serve`.
"""
# no `from __future__ import annotations`: FastAPI must see the Request annotation itself
# through Serve's class-based ingress

import asyncio
import dataclasses
import importlib.metadata as md
import json
import logging
import os
import shutil
import time
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from PIL import Image
from ray import serve
from starlette.exceptions import HTTPException as StarletteHTTPException

from img2cadseq.cad.variables import EditError, Variable, checked_values
from img2cadseq.config import InputError
from img2cadseq.models.image2points import ImageToPointsConfig
from img2cadseq.pipeline.candidates import Reconstruction, rank
from img2cadseq.pipeline.chain import (PreparedCloud, SampleRequest, apply_fits, candidate_jobs, fit_jobs,
                                       job_picture, prepare_cloud, snap_settings)
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.picture import picture_summary
from img2cadseq.pipeline.outputs import units_note, variable_unit
from img2cadseq.ray_session import free_port
from img2cadseq.runs.layout import RunLayout, portable_name, resolve_run
from img2cadseq.runs.stages import describe
from serve.deployments import CompileRank, PredictClouds, Sampler
from serve.inputs import read_upload
from serve.results import MEDIA_TYPES, ResultStore
from serve.settings import ServeSettings, parse_settings, read_config

STATIC = Path(__file__).with_name("static")
RESULT_BASE = "model"   # a result's files are model.step, model.json, ... (`outputs.write_result`)
# the answer's "files" keys -> the suffix `outputs.write_result` gives each file
RESULT_URLS = {"step": "step", "json": "json", "cadquery": "py", "mesh": "stl", "glb": "glb", "points": "points.ply",
               "preview": "preview.png", "variables": "variables.json", "report": "report.json"}
OPTION_FIELDS = ("candidates", "seed", "steps", "size_mm", "snap", "fit")
BOOLEANS = {"true": True, "1": True, "yes": True, "on": True, "false": False, "0": False, "no": False, "off": False}
MAX_SEED = 2 ** 63 - 1
MAX_VIEWS = 8
log = logging.getLogger("ray.serve")


class BadRequest(Exception):
    def __init__(self, message: str, status: int = 400, retry_after: int | None = None):
        super().__init__(message)
        self.status, self.retry_after = status, retry_after


def error(message: str, status: int, retry_after: int | None = None) -> JSONResponse:
    headers = {"Retry-After": str(retry_after)} if retry_after else None
    return JSONResponse({"error": " ".join(str(message).split())[:500]}, status_code=status, headers=headers)


app = FastAPI(title="Img2CADSeq", docs_url=None, redoc_url=None)


@app.exception_handler(StarletteHTTPException)
async def _http_error(request, exc):
    return error(exc.detail if isinstance(exc.detail, str) else "bad request", exc.status_code)


@app.exception_handler(RequestValidationError)
async def _validation_error(request, exc):
    return error("bad request: " + "; ".join(str(e.get("msg", e)) for e in exc.errors())[:300], 400)


@app.exception_handler(Exception)
async def _internal_error(request, exc):
    log.exception("internal error")
    return error(f"internal error ({type(exc).__name__})", 500)


def _int_field(form, name: str, default: int, low: int, high: int) -> int:
    raw = form.get(name)
    if raw is None or raw == "":
        return default
    if not isinstance(raw, str):
        raise BadRequest(f"{name}: expected a number, not a file")
    try:
        value = int(raw.strip())
    except ValueError:
        raise BadRequest(f"{name}: expected an integer, got {raw[:40]!r}") from None
    if not low <= value <= high:
        raise BadRequest(f"{name}: must be between {low} and {high}, got {value}")
    return value


def _bool_field(form, name: str, default: bool) -> bool:
    raw = form.get(name)
    if raw is None or raw == "":
        return default
    if not isinstance(raw, str):
        raise BadRequest(f"{name}: expected true or false, not a file")
    if raw.strip().lower() not in BOOLEANS:
        raise BadRequest(f"{name}: expected true or false, got {raw[:40]!r}")
    return BOOLEANS[raw.strip().lower()]


def _size_field(form) -> float | None:
    raw = form.get("size_mm")
    if raw is None or raw == "":
        return None
    if not isinstance(raw, str):
        raise BadRequest("size_mm: expected a number, not a file")
    try:
        value = float(raw.strip())
    except ValueError:
        raise BadRequest(f"size_mm: expected a length in mm, got {raw[:40]!r}") from None
    if not 0 < value <= 1e6:
        raise BadRequest(f"size_mm: must be a positive length in mm (at most 1e6), got {raw[:40]}")
    return value


def describe_served(settings: ServeSettings) -> dict:
    """The served run's stages, profile, settings and versions; `name` is the run as the
    page shows it (`portable_name`: never this machine's path)."""
    out = describe(settings.run)
    out["name"] = portable_name(settings.run)
    out["profile"] = (out.get("job") or {}).get("profile")
    out["sampler"] = settings.to_dict()["sampler"]
    out["limits"] = settings.to_dict()["limits"]
    out["versions"] = {p: md.version(p) for p in ("img2cadseq", "ray", "torch", "cadquery", "numpy", "fastapi")}
    return json.loads(json.dumps(out, default=str))


@serve.deployment
@serve.ingress(app)
class Ingress:
    def __init__(self, image2points, sampler, compiler, settings: ServeSettings):
        self.i2p, self.sampler, self.compiler = image2points, sampler, compiler
        self.settings = settings
        self.limits = self.settings.limits
        res = self.settings.results
        self.store = ResultStore(res.dir, res.max_age_s, res.max_bytes)
        self.inflight = 0
        self._i2p_config = None
        self._model_info = None
        self._pruned_at = 0.0

    # --- plumbing ----------------------------------------------------------------------

    async def _call(self, method, *args):
        """A downstream call; a replica that died mid-call is retried once, then 503."""
        import ray.exceptions as rex  # Ray: loaded only where it is needed
        for attempt in (0, 1):
            try:
                return await method.remote(*args)
            except (rex.RayActorError, rex.ActorUnavailableError) as e:
                if attempt:
                    raise BadRequest(f"a serving stage is unavailable ({type(e).__name__}); retry shortly",
                                     503, retry_after=2) from None
                await asyncio.sleep(0.5)

    async def i2p_config(self):
        """The served image -> points model's `ImageToPointsConfig`, or None without one."""
        if self._i2p_config is None:
            cfg = await self._call(self.i2p.config)
            self._i2p_config = ImageToPointsConfig(**cfg) if cfg else False
        return self._i2p_config or None

    async def _form(self, request: Request):
        ctype = request.headers.get("content-type", "")
        if not ctype.startswith("multipart/form-data"):
            raise BadRequest("expected a multipart/form-data body (the file under 'file' or 'files')")
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > self.limits.max_body_bytes):
            raise BadRequest(f"the request is larger than the {self.limits.max_body_bytes:,} bytes accepted", 413)
        try:
            return await request.form(max_files=self.limits.max_batch_files + 1, max_fields=len(OPTION_FIELDS) + 2,
                                      max_part_size=64 * 1024)
        except Exception as e:  # starlette's parser: MultiPartException, HTTPException, ...
            raise BadRequest(f"malformed multipart body ({getattr(e, 'detail', None) or e})") from None

    def _options(self, form, file_field: str) -> dict:
        unknown = [k for k in form.keys() if k not in (file_field, *OPTION_FIELDS)]
        if unknown:
            raise BadRequest(f"unknown field {unknown[0]!r}; send the file as {file_field!r} and options among "
                             f"{', '.join(OPTION_FIELDS)}")
        lim = self.limits
        return {"candidates": _int_field(form, "candidates", self.settings.sampler.candidates, 1, lim.max_candidates),
                "seed": _int_field(form, "seed", 0, 0, MAX_SEED),
                "steps": _int_field(form, "steps", self.settings.sampler.steps, 1, lim.max_steps),
                "size_mm": _size_field(form),
                "snap": _bool_field(form, "snap", self.settings.sampler.snap),
                "fit": _bool_field(form, "fit", self.settings.sampler.fit)}

    async def _read(self, upload) -> tuple[str, bytes]:
        if isinstance(upload, str) or not hasattr(upload, "read"):
            raise BadRequest("the file field must be a file upload (multipart filename), not text")
        content = await upload.read(self.limits.max_upload_bytes + 1)
        name = upload.filename or "upload"
        if len(content) > self.limits.max_upload_bytes:
            raise BadRequest(f"{name}: larger than the {self.limits.max_upload_bytes:,} bytes accepted", 413)
        return name, content

    def _admit(self, n: int) -> None:
        if self.inflight + n > self.limits.max_inflight:
            raise BadRequest(f"busy: {self.inflight} requests in progress (limit {self.limits.max_inflight}); "
                             f"retry shortly", 429, retry_after=1)
        self.inflight += n

    def _prune(self) -> None:
        if time.time() - self._pruned_at > 10:
            self._pruned_at = time.time()
            self.store.prune()

    # --- one reconstruction: the chain's steps (pipeline.chain), fanned out and gathered ---

    def _request_options(self, opts: dict) -> ReconstructOptions:
        """The served options with what the request may change."""
        return dataclasses.replace(self.settings.sampler, candidates=opts["candidates"], steps=opts["steps"],
                                   snap=opts["snap"], fit=opts["fit"])

    async def _prepare(self, uploads: list, folder: Path) -> PreparedCloud:
        """prepare_cloud: the views' clouds predicted by PredictClouds and fused, or the points normalised."""
        if uploads[0].kind != "image":
            return prepare_cloud(points=uploads[0].data)
        i2p_cfg = await self.i2p_config()
        if i2p_cfg is None:
            raise BadRequest("this run has no image -> points model: send a point file", 422)
        Image.fromarray(uploads[0].data).save(folder / "input.png")
        predicted = await asyncio.gather(*(self._call(self.i2p.predict, u.data) for u in uploads))
        return prepare_cloud(predicted=list(predicted), image2points_config=i2p_cfg)

    async def _reconstruct(self, files: list[tuple[str, bytes]], opts: dict) -> dict:
        """files: one (name, content), or several images: views of one part."""
        uploads = []
        for name, content in files:
            try:
                uploads.append(await asyncio.to_thread(read_upload, content, name, self.limits.max_pixels,
                                                       self.limits.max_triangles))
            except InputError as e:
                raise BadRequest(str(e)) from None
        if len(uploads) > 1 and any(u.kind != "image" for u in uploads):
            raise BadRequest("several files are views of one part: send images only (one point file at most)")
        upload, name = uploads[0], files[0][0]
        rid, folder = self.store.new()
        clock, timings = time.perf_counter(), {}

        def lap(stage):
            nonlocal clock
            now = time.perf_counter()
            timings[stage] = round(now - clock, 3)
            clock = now
        options, seed, size_mm = self._request_options(opts), opts["seed"], opts["size_mm"]
        prepared = await self._prepare(uploads, folder)
        if upload.kind == "image":
            lap("image_to_points_s")
        sampled = await self._call(self.sampler.sample, SampleRequest(prepared.cloud, options.candidates, seed,
                                                                      options.steps, retrieved=options.retrieved))
        lap("sample_s")
        snap = snap_settings(options, prepared.mm_per_unit, size_mm)
        previews = {i: str(folder / f"sample_{i:02d}.png") for i in range(len(sampled.tokens))}
        jobs = candidate_jobs(sampled, prepared.cloud, seed, options, snap, [previews[i] for i in sorted(previews)],
                              prepared.picture)
        ranked = rank(list(await asyncio.gather(*(self._call(self.compiler.compile, job) for job in jobs))))
        lap("compile_rank_s")
        if options.fit:
            fits = fit_jobs(ranked, options.fit_candidates, prepared.cloud, seed, options, snap, previews,
                            picture=prepared.picture)
            ranked = apply_fits(ranked, list(await asyncio.gather(*(self._call(self.compiler.fit, j) for j in fits))))
            lap("fit_s")
        rec = Reconstruction(ranked, prepared.cloud, sampled.refined, sampled.scores, prepared.kind, prepared.scale,
                             prepared.translate, prepared.framing, {"scan": upload.scan} if upload.scan else {},
                             job_picture(options, prepared.picture))
        report = await self._call(self.compiler.write_result, rec, str(folder / RESULT_BASE), size_mm,
                                  {c.sample: previews[c.sample] for c in ranked if c.valid})
        lap("write_result_s")
        result = self._result_body(rid, name, upload, len(uploads), opts, rec, report)
        result["timings"] = timings
        (folder / "result.json").write_text(json.dumps(result, indent=1))
        return result

    def _result_body(self, rid: str, name: str, upload, views: int, opts: dict, rec: Reconstruction,
                     report: dict) -> dict:
        """The HTTP answer: the report's facts with the URLs of the files."""
        base = f"/v1/results/{rid}"
        result = {"id": rid, "filename": name, "input": upload.kind, "format": upload.format, "views": views,
                  "options": opts, "units": units_note(upload.kind, opts["size_mm"]),
                  "variable_unit": variable_unit(upload.kind, opts["size_mm"]), "best": None, "files": {}}
        result["candidates"] = [
            {"rank": c.rank, "sample": c.sample, "valid": c.valid, "reason": c.reason, "chamfer": c.chamfer,
             "faces": c.faces, "snap": c.snap, **({"retrieved": c.retrieved} if c.retrieved else {}),
             "preview": f"{base}/sample_{c.sample:02d}.png" if c.valid else None,
             "glb": f"{base}/sample_{c.sample:02d}.glb" if c.valid else None, **({"fit": c.fit} if c.fit else {}),
             **({"picture": picture_summary(c.picture), "score": c.score} if c.picture else {})}
            for c in rec.candidates]
        if upload.kind == "image":
            result["files"]["input"] = f"{base}/input.png"
            result["framing"] = rec.framing
            if report.get("picture"):  # the camera found in each view, and the outline the page draws
                result["picture"] = report["picture"]
        if upload.scan is not None:
            result["scan"] = upload.scan
        if "error" in report:
            result["export_error"] = report["error"]
        elif report["best"] is not None:
            best = report["best"]
            result["best"] = {k: best[k] for k in ("rank", "sample", "chamfer", "faces", "snapped", "fitted")}
            result["variables"] = best["variables"]
            result["files"].update({key: f"{base}/{best['files'][ext]}" for key, ext in RESULT_URLS.items()})
            result["files"]["sheet"] = f"{base}/{RESULT_BASE}.candidates.png"
        return result

    # --- editing a result --------------------------------------------------------------------

    def _variables(self, rid: str) -> list[dict]:
        path = self.store.path(rid, f"{RESULT_BASE}.variables.json")
        if path is None:
            raise BadRequest(f"no result {rid[:40]!r} with named dimensions (a reconstruction with a valid part)", 404)
        return json.loads(path.read_text())

    async def _edit(self, rid: str, values: dict) -> dict:
        """A new result: the part of result `rid` with `values` (checked) in its script."""
        parent = json.loads(self.store.path(rid, "result.json").read_text())
        new, folder = self.store.new()
        unit = parent.get("variable_unit", "mm")
        done = await self._call(self.compiler.edit, {"source": str(self.store.root / rid), "folder": str(folder),
                                                     "values": values, "unit": unit})
        if "error" in done:
            shutil.rmtree(folder, ignore_errors=True)
            raise BadRequest(done["error"])
        base = f"/v1/results/{new}"
        files = {key: f"{RESULT_BASE}.{ext}" for key, ext in RESULT_URLS.items()}
        files["input"] = "input.png"
        result = {"id": new, "parent": rid, "filename": parent.get("filename"), "input": parent.get("input"),
                  "edited": values, "units": parent.get("units"), "variable_unit": unit,
                  "variables": done["variables"],
                  "files": {key: f"{base}/{name}" for key, name in files.items() if name in done["files"]}}
        (folder / "result.json").write_text(json.dumps(result, indent=1))
        return result

    async def _timed(self, files: list[tuple[str, bytes]], opts: dict) -> dict:
        try:
            return await asyncio.wait_for(self._reconstruct(files, opts), self.limits.request_timeout_s)
        except asyncio.TimeoutError:
            raise BadRequest(f"{files[0][0]}: not finished in {self.limits.request_timeout_s:g} s; retry later", 503,
                             retry_after=5) from None

    # --- routes ----------------------------------------------------------------------------

    @app.post("/v1/reconstruct")
    async def reconstruct(self, request: Request):
        try:
            form = await self._form(request)
            if "file" not in form:
                raise BadRequest("no 'file' field: send the image or point file as multipart field 'file'")
            views = form.getlist("file")
            if len(views) > MAX_VIEWS:
                raise BadRequest(f"{len(views)} 'file' fields: at most {MAX_VIEWS} views of one part "
                                 "(use /v1/reconstruct/batch with 'files' for several parts)")
            opts = self._options(form, "file")
            files = [await self._read(v) for v in views]
            self._admit(1)
            try:
                self._prune()
                return await self._timed(files, opts)
            finally:
                self.inflight -= 1
        except BadRequest as e:
            return error(str(e), e.status, e.retry_after)

    @app.post("/v1/reconstruct/batch")
    async def reconstruct_batch(self, request: Request):
        try:
            form = await self._form(request)
            files = form.getlist("files")
            if not files:
                raise BadRequest("no 'files' field: send each image or point file as a multipart field 'files'")
            if len(files) > self.limits.max_batch_files:
                raise BadRequest(f"{len(files)} files; at most {self.limits.max_batch_files} per batch")
            opts = self._options(form, "files")
            self._admit(len(files))
        except BadRequest as e:
            return error(str(e), e.status, e.retry_after)
        try:
            self._prune()

            async def one(upload):
                name = getattr(upload, "filename", None) or "upload"
                try:
                    name, content = await self._read(upload)
                    return await self._timed([(name, content)], opts)
                except BadRequest as e:
                    return {"filename": name, "error": " ".join(str(e).split())[:500], "status": e.status}
                except Exception as e:  # our fault, but it costs this item only
                    log.exception("batch item failed")
                    return {"filename": name, "error": f"internal error ({type(e).__name__})", "status": 500}

            items = await asyncio.gather(*(one(u) for u in files))
            return {"items": items, "ok": sum("error" not in i for i in items), "failed": sum("error" in i for i in items)}
        finally:
            self.inflight -= len(files)

    @app.get("/v1/results/{rid}/variables")
    async def variables(self, rid: str):
        try:
            return {"id": rid, "variables": self._variables(rid)}
        except BadRequest as e:
            return error(str(e), e.status)

    @app.post("/v1/results/{rid}/edit")
    async def edit(self, request: Request, rid: str):
        try:
            variables = self._variables(rid)
            try:
                body = await request.json()
            except ValueError:
                raise BadRequest("expected a JSON body {\"variables\": {name: number, ...}}") from None
            if not isinstance(body, dict) or set(body) != {"variables"}:
                raise BadRequest("expected a JSON body {\"variables\": {name: number, ...}} and nothing else")
            try:
                values = checked_values([Variable(**v) for v in variables], body["variables"])
            except EditError as e:
                raise BadRequest(str(e)) from None
            self._admit(1)
            try:
                return await self._edit(rid, values)
            finally:
                self.inflight -= 1
        except BadRequest as e:
            return error(str(e), e.status, e.retry_after)

    @app.get("/v1/results/{rid}/{name}")
    async def result_file(self, rid: str, name: str):
        path = self.store.path(rid, name)
        if path is None:
            return error(f"no result file {name!r} for id {rid[:40]!r}", 404)
        return FileResponse(path, media_type=MEDIA_TYPES.get(path.suffix, "application/octet-stream"),
                            filename=path.name if path.suffix in (".step", ".json", ".py", ".stl", ".glb") else None)

    @app.get("/healthz")
    async def healthz(self):
        return {"status": "ok", "inflight": self.inflight}

    @app.get("/v1/model")
    async def model(self):
        if self._model_info is None:  # read once: the run does not change under a replica
            self._model_info = await asyncio.to_thread(describe_served, self.settings)
        return self._model_info

    @app.get("/")
    async def page(self):
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.get("/static/{name:path}")
    async def static(self, name: str):
        parts = name.split("/")
        path = STATIC.joinpath(*parts)
        if any(not p or p.startswith(".") for p in parts) or not path.is_file():
            return error(f"no static file {name[:80]!r}", 404)
        media = {".js": "text/javascript", ".css": "text/css", ".html": "text/html"}.get(path.suffix)
        return FileResponse(path, media_type=media)


def build_app(args: dict | None = None):
    """The Serve application for the `args` of serve/config.yaml (see serve/settings.py)."""
    settings = parse_settings(args)
    run = resolve_run(settings.run).resolve()
    RunLayout(run).require_trained()
    settings.run = str(run)
    settings.results.dir = str(Path(settings.results.dir).resolve())
    d = settings.deployment
    s = settings.sampler
    i2p = PredictClouds.options(**d("PredictClouds").options()).bind(
        str(run), d("PredictClouds").max_batch_size, d("PredictClouds").batch_wait_timeout_s,
        d("PredictClouds").torch_threads)
    sampler = Sampler.options(**d("Sampler").options()).bind(
        str(run), s.to_dict(), d("Sampler").max_batch_size, d("Sampler").batch_wait_timeout_s,
        d("Sampler").torch_threads)
    compiler = CompileRank.options(**d("CompileRank").options()).bind(s.compile_timeout_s)
    return Ingress.options(**d("Ingress").options()).bind(i2p, sampler, compiler, settings)


def serve_forever(config: str | None = None, run: str | None = None, host: str | None = None,
                  port: int | None = None) -> int:
    """`img2cadseq serve`: the application of a config file (default serve/config.yaml),
    with the run, host and port overridden when given; runs until interrupted."""

    import ray  # Ray: loaded only where it is needed
    whole, entry = read_config(config)
    args = dict(entry.get("args") or {})
    if run:
        args["run"] = run
    http = dict(whole.get("http_options") or {})
    http["host"] = host or http.get("host", "127.0.0.1")
    http["port"] = port or http.get("port", 8000)
    application = build_app(args)  # checks the settings and the run before Ray starts
    if not ray.is_initialized():
        if os.environ.get("RAY_ADDRESS"):
            ray.init()
        else:
            # Ray's HTTP head on a free port, never a `ray start` cluster's 8265
            ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, dashboard_port=free_port())
    serve.start(http_options=http)
    serve.run(application, name=entry.get("name", "img2cadseq"), route_prefix=entry.get("route_prefix", "/"))
    print(f"serving {args.get('run') or 'the shipped model'} on http://{http['host']}:{http['port']}/ (Ctrl-C to stop)",
          flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        serve.shutdown()
    return 0


__all__ = ["build_app", "serve_forever", "app", "Ingress"]
