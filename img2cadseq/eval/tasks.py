"""The per-shape work of an evaluation, as plain functions that Ray runs in its worker
processes (spawned, so OpenCascade never runs in a forked child): compile, sample, score.

A program is passed as a `CADProgram`, a DeepCAD JSON string, or the Exception that
stood in the way of decoding it; every function returns a dict per item and never
raises for a bad shape: the reason goes into "error" and the batch goes on.

The `*_limited` forms are what the evaluation submits: each model runs in the Ray
worker's own isolated child process (`isolated.process_worker`) under a time limit, so
a program OpenCascade never finishes is an error row with reason Timeout, its child is
replaced, and the worker goes on with the next model.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.cad.errors import CADError
from img2cadseq.eval import metrics as M
from img2cadseq.isolated import process_worker
from img2cadseq.pipeline.compile_check import render_shape
from img2cadseq.reasons import compose, plain_reason

# one model's compile(s), points, metrics and renders; far above the slowest model measured (docs/reliability.md)
MODEL_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class NoProgram:
    """What stood in the way of a program, as plain data: an exception does not always
    survive the pipe to the child (a CADError subclass with its own __init__ does not)."""
    reason: str


def _plain(program):
    return NoProgram(plain_reason(program)) if isinstance(program, Exception) else program


def _compile(program):
    """program -> (shape, None), or (None, reason)."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    if program is None:
        return None, compose("no prediction", "the method gave no program")
    if isinstance(program, Exception):
        return None, plain_reason(program)
    if isinstance(program, NoProgram):
        return None, program.reason
    try:
        if isinstance(program, str):
            try:
                data = json.loads(program)
            except json.JSONDecodeError as e:
                return None, compose("unreadable program", f"not valid DeepCAD JSON (line {e.lineno})")
            program = program_from_deepcad(data)
        return kernel.compile_valid(program)[0], None
    except (CADError, ValueError, RuntimeError, KeyError) as e:
        return None, plain_reason(e)


def _render(shape, size: int):
    try:
        return render_shape(shape, size)
    except Exception:  # a figure tile, never a reason to lose the metrics
        return None


def pair_metrics(pred, truth, n_points: int, seed: int, render_size: int = 0) -> dict:
    """{"metrics": reconstruction_metrics(...)} or {"error": reason}; with render_size also
    "pred_image" / "truth_image" (render_size^2 x 3 uint8, None when there is no solid)."""
    out = {}
    pred_shape, reason = _compile(pred)
    truth_shape, truth_reason = _compile(truth)
    if render_size:
        out["pred_image"] = _render(pred_shape, render_size) if pred_shape is not None else None
        out["truth_image"] = _render(truth_shape, render_size) if truth_shape is not None else None
    if truth_shape is None:
        return {**out, "error": truth_reason.replace(": ", ": the ground truth: ", 1)}
    if pred_shape is None:
        return {**out, "error": reason}
    try:
        out["metrics"] = M.reconstruction_metrics(pred_shape, truth_shape, n_points, seed)
    except (ValueError, RuntimeError) as e:
        out["error"] = plain_reason(e, "measuring the prediction against the ground truth")
    return out


def pair_metrics_limited(pred, truth, n_points: int, seed: int, render_size: int = 0,
                         timeout_s: float = MODEL_TIMEOUT_S) -> dict:
    """pair_metrics under `timeout_s` in this process's isolated child."""
    try:
        return process_worker().call(pair_metrics, _plain(pred), truth, n_points, seed, render_size,
                                     timeout=timeout_s)
    except Exception as e:  # Timeout, a crashed child, or what pair_metrics raised
        return {"error": plain_reason(e, "measuring the prediction")}


def shape_cloud(program, n_points: int, seed: int, cloud: bool = True) -> dict:
    """{"valid", "error", "key" (`geometry_key`), "cloud" (n_points, 3) in the unconditional
    metrics' frame (`fit_unit_cube`, centroid at 0, max |coord| 1) or None}."""
    shape, reason = _compile(program)
    if shape is None:
        return {"valid": False, "error": reason, "key": None, "cloud": None}
    try:
        key = M.geometry_key(shape)
        pts = M.fit_unit_cube(M.labelled_surface_points(shape, n_points, seed).points) if cloud else None
    except (ValueError, RuntimeError) as e:
        return {"valid": False, "error": plain_reason(e, "sampling the solid's surface"), "key": None, "cloud": None}
    return {"valid": True, "error": None, "key": key, "cloud": None if pts is None else pts.astype(np.float32)}


def shape_cloud_limited(program, n_points: int, seed: int, cloud: bool = True,
                        timeout_s: float = MODEL_TIMEOUT_S) -> dict:
    """shape_cloud under `timeout_s` in this process's isolated child."""
    try:
        return process_worker().call(shape_cloud, _plain(program), n_points, seed, cloud,
                                     timeout=timeout_s)
    except Exception as e:
        return {"valid": False, "error": plain_reason(e, "compiling the sample"), "key": None, "cloud": None}


def cloud_chunk(items: list[tuple], n_points: int, cloud: bool) -> list[dict]:
    """shape_cloud_limited over [(program, seed)]."""
    return [shape_cloud_limited(p, n_points, s, cloud) for p, s in items]


def pairwise_chamfer_on_ray(gen: list[np.ndarray], ref: list[np.ndarray], rows_per_task: int = 32) -> np.ndarray:
    """`metrics.pairwise_chamfer(gen, ref)` (squared), its rows split over Ray tasks."""
    import ray  # Ray: loaded only where it is needed
    if not gen or not ref:
        raise ValueError("pairwise Chamfer of an empty set")
    ref_ref = ray.put(ref)
    remote = ray.remote(num_cpus=1, max_retries=1)(M.pairwise_chamfer)
    futures = [remote.remote(gen[a:a + rows_per_task], ref_ref) for a in range(0, len(gen), rows_per_task)]
    return np.concatenate(ray.get(futures), axis=0)
