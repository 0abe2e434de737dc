"""Property-based fuzzing of what the project reads from outside.

Four targets, each a function from one plain-data case to an outcome:

- "deepcad": a cad_json document -> `program_from_deepcad` -> `kernel.compile_valid`
  -> the hierarchical round trip; typed errors: `CADError`.
- "tokens": a token sequence -> `HierarchicalTokenizer.decode` (the shipped VQ-VAEs),
  under the hierarchical and the flat encoding, strict or not; typed: `TokenError`,
  `CADError` (`decode` hands them back as the sequence's entry).
- "features": raw feature rows -> `decode_program` / `decode_program_flat` (exact or
  lenient config) or `features_to_program`; typed: `CADError`.
- "inputs": the bytes of an image, point or mesh file -> `inputs.load_image` /
  `load_points` / `geometry.scan.load_scan`, the checks `img2cadseq reconstruct` runs
  before loading a model; typed: `InputError`.

An outcome is "ok", "typed" (one of the target's types, with a one-line message) or
"untyped" (anything else, or a typed error whose message is not one line): a bug.
`run_case(target, case)` is what an `IsolatedWorker` runs, so that a case that hangs
(OpenCascade on a bad program) is timed out and counted instead of stopping the run.

The strategies that draw the cases need hypothesis, a dev dependency: it is imported
inside the functions that build them, so this module imports without it. They are
shared by tests/test_fuzz_hypothesis.py (a few hundred cases in CI) and
jobs/fuzz_inputs.py (thousands, with a table of outcomes).
"""
from __future__ import annotations

import copy
import io
import json
import math
import os
import tempfile
import traceback
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image

from img2cadseq.cad.deepcad_json import program_from_deepcad, program_to_deepcad
from img2cadseq.cad.errors import CADError
from img2cadseq.config import InputError
from img2cadseq.encoding.flat import decoder_for, encoder_for
from img2cadseq.encoding.hierarchy import HierarchyConfig, ProgramFeatures, decode_program, encode_program
from img2cadseq.encoding.tokens import LENIENT, TokenError, TokenLayout, features_to_program
from img2cadseq.geometry.scan import MESH_SUFFIXES, load_scan
from img2cadseq.isolated import WorkerCrashed, WorkerError, WorkerTimeout
from img2cadseq.models.levels import FeatureCodec, level_spec
from img2cadseq.models.tokenizer import HierarchicalTokenizer
from img2cadseq.pipeline.inputs import load_image, load_points
from img2cadseq.runs.layout import SHIPPED_RUN
from img2cadseq.runs.stages import load_tokenizer
from img2cadseq.synth.families import FAMILIES, generate_part

TARGETS = ("deepcad", "tokens", "features", "inputs")
ENCODINGS = ("hierarchical", "flat")
# Values that have broken parsers before: non-finite, huge, zero, negative, wrong types.
BAD_VALUES = [float("nan"), float("inf"), -float("inf"), 1e300, -1.0, 0.0, "x", None, [], {}, 1e-12, 5]
SPECIAL_FLOATS = [0.0, -0.0, 1.0, -1.0, 0.5, math.pi, 2 * math.pi, -math.pi, 1e-9, 1e-300, 1e6, 1e12, 1e300,
                  float("nan"), float("inf"), -float("inf")]
MAX_FILE_BYTES = 64 * 1024


# --- running one case ------------------------------------------------------------------

def _where(e: BaseException) -> str:
    """file:line of the deepest frame in this package (the last frame when none is)."""
    frames = traceback.extract_tb(e.__traceback__)
    ours = [f for f in frames if "img2cadseq" in f.filename and not f.filename.endswith("fuzzing.py")]
    f = (ours or frames or [None])[-1]
    return f"{Path(f.filename).name}:{f.lineno}" if f else ""


def outcome(fn, typed: tuple[type, ...]) -> dict:
    """{"status": "ok" | "typed" | "untyped", "type", "message", "where"} of calling fn()."""
    try:
        fn()
    except typed as e:
        message = str(e)
        if "\n" in message:
            return {"status": "untyped", "type": f"{type(e).__name__} (message not one line)",
                    "message": message[:300], "where": _where(e)}
        return {"status": "typed", "type": type(e).__name__, "message": message[:300]}
    except Exception as e:
        first = (str(e).splitlines() or [""])[0]
        return {"status": "untyped", "type": type(e).__name__, "message": first[:300], "where": _where(e)}
    return {"status": "ok"}


def run_deepcad(doc) -> None:
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    program = program_from_deepcad(doc)
    kernel.compile_valid(program)
    decode_program(encode_program(program))


@lru_cache(maxsize=None)
def tokenizer(encoding: str):
    """The shipped VQ-VAEs as a tokenizer. For "flat" the same networks, with codecs of the
    flat specs and the same statistics: their rows are no trained flat model's, but every
    decoded row reaches the flat decoder, which is what is fuzzed."""

    torch.set_num_threads(1)  # one small model per case: threads only add overhead
    tok = load_tokenizer(SHIPPED_RUN)
    if encoding == "hierarchical":
        return tok
    models = {level: (model, FeatureCodec(level_spec(level, encoding), c.mean, c.std, c.lo, c.hi))
              for level, (model, c) in tok.models.items()}
    return HierarchicalTokenizer(models)


def shipped_layout():
    """The token layout of the shipped model (read without loading any network)."""
    return TokenLayout(**json.loads((SHIPPED_RUN / "tokens" / "layout.json").read_text())["layout"])


def run_tokens(case: dict) -> None:
    entry = tokenizer(case["encoding"]).decode([case["tokens"]], strict=case["strict"])[0]
    if isinstance(entry, Exception):
        raise entry  # decode hands back what stopped a sequence: classify it as if raised


def run_features(case: dict) -> None:
    feats = ProgramFeatures(*(np.asarray(case[k], dtype) for k, dtype in
                              (("eb", float), ("sp", float), ("sp_block", np.int64), ("cc", float),
                               ("cc_loop", np.int64))))
    cfg = LENIENT if case["lenient"] else HierarchyConfig()
    if case["via"] == "features_to_program":
        features_to_program(feats, "fuzz", cfg, encoding=case["encoding"])
    else:
        decoder_for(case["encoding"])(feats, cfg, "fuzz")


def run_input(case: dict) -> None:
    with tempfile.TemporaryDirectory(prefix="img2cadseq-fuzz-") as tmp:
        path = Path(tmp) / f"input{case['suffix']}"
        path.write_bytes(case["data"])
        if case["kind"] == "image":
            load_image(path, case.get("size"))
        elif case["kind"] == "scan":
            load_scan(path, units=case.get("units", "mm"), max_triangles=case.get("max_triangles", 2_000_000),
                      n_points=case.get("n_points", 256), seed=case.get("seed", 0))
        else:
            load_points(path)


def typed_errors(target: str) -> tuple[type, ...]:
    if target == "tokens":
        return (TokenError, CADError)
    if target == "inputs":
        return (InputError,)
    return (CADError,)


_RUNNERS = {"deepcad": run_deepcad, "tokens": run_tokens, "features": run_features, "inputs": run_input}


def run_case(target: str, case) -> dict:
    """The outcome of one case (the `IsolatedWorker` entry point: plain data in and out)."""
    with warnings.catch_warnings():  # numpy's divide-by-zero warnings are not what is fuzzed
        warnings.simplefilter("ignore")
        return outcome(lambda: _RUNNERS[target](case), typed_errors(target))


def check(target: str, case, worker=None, timeout: float = 30.0) -> dict:
    """run_case here, or in `worker` under `timeout` (a hang is then an outcome of its own:
    status "hang"; a dead worker is an untyped "WorkerCrashed")."""
    if worker is None:
        return run_case(target, case)
    try:
        return worker.call("img2cadseq.testing.fuzzing:run_case", target, case, timeout=timeout)
    except WorkerTimeout as e:
        return {"status": "hang", "type": "hang", "message": str(e)}
    except WorkerCrashed as e:
        return {"status": "untyped", "type": "WorkerCrashed", "message": str(e)}
    except WorkerError as e:
        return {"status": "untyped", "type": e.type_name, "message": str(e)}


def describe(result: dict) -> str:
    """One line for a failed outcome: type, where it was raised, message."""
    where = f" at {result['where']}" if result.get("where") else ""
    return f"{result['type']}{where}: {result['message']}"


# --- base documents ----------------------------------------------------------------------

@lru_cache(maxsize=1)
def synthetic_documents() -> tuple[dict, ...]:
    """Two generated parts of each family as cad_json: valid programs to mutate."""
    return tuple(program_to_deepcad(generate_part(i)) for i in range(2 * len(FAMILIES)))


def read_documents(paths) -> tuple[dict, ...]:
    return tuple(json.loads(Path(p).read_text()) for p in paths)


# --- strategies (hypothesis) -------------------------------------------------------------

def _st():
    """hypothesis' strategies module. hypothesis is a dev dependency (pyproject.toml), not in
    the production image: it is imported here, by the functions that build strategies, so
    that importing this module (a worker's `run_case`, `jobs/fuzz_inputs.py --help`) does
    not need it."""
    from hypothesis import strategies as st  # dev-only dependency: imported where it is used
    return st


def numbers(finite: bool = False):
    """Mostly ordinary floats, sometimes the values that break arithmetic. finite: none
    that is NaN, infinite or past +-1e9 (what the checked readers refuse first), so that
    cases go deeper; subnormals and zeros stay."""
    st = _st()
    if finite:
        return st.one_of(st.floats(-2.0, 2.0), st.sampled_from([v for v in SPECIAL_FLOATS if abs(v) <= 1e9]),
                         st.floats(-1e9, 1e9))
    return st.one_of(st.floats(-2.0, 2.0), st.sampled_from(SPECIAL_FLOATS), st.floats())


def json_values(max_leaves: int = 12):
    st = _st()
    leaves = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), numbers(), st.text(max_size=8),
                       st.sampled_from(["Line3D", "Arc3D", "Circle3D", "ExtrudeFeature", "Sketch", "x"]))
    return st.recursive(leaves, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                        st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                        max_leaves=max_leaves)


def random_json_documents():
    """Any JSON value, and mappings with DeepCAD's two keys holding anything."""
    st = _st()
    return st.one_of(json_values(), st.fixed_dictionaries({"entities": json_values(), "sequence": json_values()}))


def _paths(node, prefix=()):
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


def _mutate_once(draw, doc) -> None:
    st = _st()
    paths = list(_paths(doc))
    if not paths:
        return
    path = draw(st.sampled_from(paths))
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    key, old = path[-1], parent[path[-1]]
    action = draw(st.sampled_from(("delete", "bad", "json", "scale")))
    if action == "delete":
        del parent[key]
    elif action == "bad":
        parent[key] = draw(st.sampled_from(BAD_VALUES))
    elif action == "json":
        parent[key] = draw(json_values(max_leaves=4))
    elif isinstance(old, (int, float)) and not isinstance(old, bool):
        parent[key] = old * draw(st.sampled_from([0.0, -1.0, 1e-9, 1e9, 1.0 + 1e-7, 3.0]))


def mutated_documents(docs):
    """One of `docs` with 1-4 mutations: a field deleted, or replaced by a bad value, by
    random JSON, or (a number) scaled (the earlier tests/test_fuzz_inputs.py, drawn by hypothesis)."""
    st = _st()
    docs = tuple(docs)

    @st.composite
    def mutated(draw):
        doc = copy.deepcopy(draw(st.sampled_from(docs)))
        for _ in range(draw(st.integers(1, 4))):
            _mutate_once(draw, doc)
        return doc
    return mutated()


def _p3(p) -> dict:
    return {"x": p[0], "y": p[1], "z": p[2]}


def _draw_curve(draw, num, angles, start, end, alone: bool) -> dict:
    st = _st()
    # a circle is a loop of its own; an arc sweeping 2 pi is one too
    kind = draw(st.sampled_from(("Circle3D", "Arc3D") if alone else ("Line3D",) * 5 + ("Arc3D",)))
    curve = {"type": kind, "start_point": _p3((*start, 0.0)), "end_point": _p3((*end, 0.0))}
    if kind != "Line3D":
        curve.update(center_point=_p3((draw(num), draw(num), 0.0)), radius=draw(num),
                     reference_vector=_p3((draw(num), draw(num), 0.0)),
                     normal=_p3((0.0, 0.0, 1.0)))
        curve["start_angle"], curve["end_angle"] = draw(angles)
    return curve


def _draw_loop(draw, num, angles) -> dict:
    """A closed polygon of 1-6 vertices (any numbers), its edges lines, arcs or circles."""
    st = _st()
    pts = draw(st.lists(st.tuples(num, num), min_size=1, max_size=6))
    curves = [_draw_curve(draw, num, angles, a, b, len(pts) == 1) for a, b in zip(pts, pts[1:] + pts[:1])]
    return {"is_outer": draw(st.booleans()), "profile_curves": curves}


AXES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _draw_transform(draw, num, aligned: bool) -> dict:
    st = _st()
    if aligned or draw(st.booleans()):
        i = draw(st.integers(0, 2))
        x, y, z = AXES[(i + 1) % 3], AXES[(i + 2) % 3], AXES[i]
    else:
        x, y, z = (tuple(draw(num) for _ in range(3)) for _ in range(3))
    return {"origin": _p3(tuple(draw(num) for _ in range(3))), "x_axis": _p3(x), "y_axis": _p3(y),
            "z_axis": _p3(z)}


def _distance(value) -> dict:
    return {"type": "DistanceExtentDefinition", "distance": {"type": "ModelParameter", "value": value}}


# Mostly what the reader takes, so that documents reach the kernel: an unknown extent
# type seldom, and a first extrude mostly a New.
EXTENT_TYPES = ("OneSideFeatureExtentType", "SymmetricFeatureExtentType", "TwoSidesFeatureExtentType") * 3 + ("Other",)
OPERATIONS = ("NewBodyFeatureOperation", "JoinFeatureOperation", "CutFeatureOperation", "IntersectFeatureOperation")
FIRST_OPERATIONS = ("NewBodyFeatureOperation",) * 4 + OPERATIONS


def _draw_document(draw) -> dict:
    st = _st()
    # sane: coordinates in [-1, 1], axis-aligned frames, positive extents and sweeps under
    # 2 pi, documents that often reach the kernel; else any finite, or any, number anywhere
    mode = draw(st.sampled_from(("sane", "finite", "any")))
    sane = mode == "sane"
    num = st.floats(-1.0, 1.0) if sane else numbers(finite=mode == "finite")
    angles = (st.tuples(st.floats(0.0, 3.0), st.floats(0.2, 3.0)).map(lambda a: (a[0], a[0] + a[1])) if sane
              else st.tuples(num, num))
    entities, sequence = {}, []
    for i in range(draw(st.integers(1, 3))):
        sid, eid = f"S{i}", f"E{i}"
        profiles = {f"P{j}": {"loops": [_draw_loop(draw, num, angles) for _ in range(draw(st.integers(1, 2)))]}
                    for j in range(draw(st.integers(1, 2)))}
        entities[sid] = {"type": "Sketch", "profiles": profiles, "transform": _draw_transform(draw, num, sane)}
        entities[eid] = {
            "type": "ExtrudeFeature", "name": f"Extrude {i + 1}",
            "profiles": [{"sketch": sid, "profile": p} for p in profiles],
            "extent_type": draw(st.sampled_from(EXTENT_TYPES)),
            "operation": draw(st.sampled_from(OPERATIONS if i else FIRST_OPERATIONS)),
            "extent_one": _distance(draw(st.floats(0.05, 1.0) if sane else num)),
            "extent_two": _distance(draw(num))}
        sequence += [{"type": "Sketch", "entity": sid}, {"type": "ExtrudeFeature", "entity": eid}]
    return {"entities": entities, "sequence": sequence}


def deepcad_like_documents():
    """Well-formed cad_json with random geometry: 1-3 extrudes of 1-2 profiles of random
    polygons, random frames, extents and operations."""
    return _st().composite(_draw_document)()


def deepcad_cases(real_docs=()):
    """Every kind of document the "deepcad" target gets (real samples when given)."""
    st = _st()
    kinds = [random_json_documents(), deepcad_like_documents(), mutated_documents(synthetic_documents())]
    if real_docs:
        kinds.append(mutated_documents(real_docs))
    return st.one_of(kinds)


def _draw_grammatical(draw, layout) -> list[int]:
    """EB (SP CC+)+ ... END PAD*: a sequence the grammar accepts, with random codes."""
    st = _st()
    off = layout.offsets
    seq = []
    for _ in range(draw(st.integers(1, 4))):
        seq.append(off["eb"] + draw(st.integers(0, layout.eb_size - 1)))
        for _ in range(draw(st.integers(1, 4))):
            seq.append(off["sp"] + draw(st.integers(0, layout.sp_size - 1)))
            seq += [off["cc"] + c for c in draw(st.lists(st.integers(0, layout.cc_size - 1), min_size=1,
                                                         max_size=8))]
    return seq + [1] + [0] * max(0, layout.seq_len - len(seq) - 1)


def _draw_mutated_tokens(draw, layout) -> list[int]:
    """A grammatical sequence with 1-4 tokens replaced, deleted or inserted (ids may lie
    just outside the vocabulary), or cut short."""
    st = _st()
    seq = _draw_grammatical(draw, layout)
    any_id = st.integers(-2, layout.vocab_size + 2)
    for _ in range(draw(st.integers(1, 4))):
        action = draw(st.sampled_from(("replace", "delete", "insert", "truncate")))
        k = draw(st.integers(0, max(0, len(seq) - 1)))
        if action == "replace" and seq:
            seq[k] = draw(any_id)
        elif action == "delete" and seq:
            del seq[k]
        elif action == "insert":
            seq.insert(k, draw(any_id))
        else:
            seq = seq[:k]
    return seq


def token_sequences(layout):
    st = _st()
    return st.one_of(
        st.lists(st.integers(0, layout.vocab_size - 1), max_size=layout.seq_len),
        st.lists(st.integers(-2, layout.vocab_size + 2), max_size=2 * layout.seq_len),
        st.composite(_draw_grammatical)(layout),
        st.composite(_draw_mutated_tokens)(layout))


def token_cases(layout=None):
    st = _st()
    layout = layout or shipped_layout()
    return st.fixed_dictionaries({"encoding": st.sampled_from(ENCODINGS), "strict": st.booleans(),
                                  "tokens": token_sequences(layout)})


def _draw_onehot(draw, n: int, width: int, finite: bool) -> np.ndarray:
    st = _st()
    if draw(st.booleans()):
        return np.eye(width)[draw(st.lists(st.integers(0, width - 1), min_size=n, max_size=n))].reshape(n, width)
    return _draw_array(draw, (n, width), finite)


def _draw_array(draw, shape, finite: bool) -> np.ndarray:
    st = _st()
    n = int(np.prod(shape))
    return np.asarray(draw(st.lists(numbers(finite), min_size=n, max_size=n)), float).reshape(shape)


def _draw_features(draw) -> dict:
    """Rows of the right shapes holding any numbers; loop and block indices mostly valid."""
    st = _st()
    finite = draw(st.booleans())
    n_eb, n_sp, n_cc = draw(st.integers(0, 3)), draw(st.integers(0, 5)), draw(st.integers(0, 14))
    eb = np.hstack([_draw_array(draw, (n_eb, 7), finite), _draw_onehot(draw, n_eb, 3, finite)])
    cc = np.hstack([_draw_array(draw, (n_cc, 5), finite), _draw_onehot(draw, n_cc, 3, finite)])
    sp_block = draw(st.lists(st.integers(-1, max(n_eb, 1)), min_size=n_sp, max_size=n_sp))
    cc_loop = sorted(draw(st.lists(st.integers(0, max(n_sp - 1, 0)), min_size=n_cc, max_size=n_cc)))
    return {"eb": eb, "sp": _draw_array(draw, (n_sp, 4), finite), "sp_block": sp_block, "cc": cc,
            "cc_loop": cc_loop}


@lru_cache(maxsize=None)
def _encoded_parts(encoding: str) -> tuple[dict, ...]:
    out = []
    for i in range(2 * len(FAMILIES)):
        f = encoder_for(encoding)(generate_part(i))
        out.append({"eb": f.eb, "sp": f.sp, "sp_block": f.sp_block, "cc": f.cc, "cc_loop": f.cc_loop})
    return tuple(out)


def _draw_perturbed(draw, encoding: str) -> dict:
    """The exact features of a generated part with 1-6 numbers replaced."""
    st = _st()
    feats = {k: np.array(v) for k, v in draw(st.sampled_from(_encoded_parts(encoding))).items()}
    finite = draw(st.booleans())
    for _ in range(draw(st.integers(1, 6))):
        name = draw(st.sampled_from(("eb", "sp", "cc")))
        a = feats[name]
        if a.size:
            a.flat[draw(st.integers(0, a.size - 1))] = draw(numbers(finite))
    return feats


def _draw_feature_case(draw) -> dict:
    st = _st()
    encoding = draw(st.sampled_from(ENCODINGS))
    feats = draw(st.one_of(st.composite(_draw_features)(), st.composite(_draw_perturbed)(encoding)))
    return {"encoding": encoding, "lenient": draw(st.booleans()),
            "via": draw(st.sampled_from(("decoder", "features_to_program"))), **feats}


def feature_cases():
    return _st().composite(_draw_feature_case)()


# --- input files -------------------------------------------------------------------------

IMAGE_FORMATS = {"PNG": ".png", "JPEG": ".jpg", "GIF": ".gif", "BMP": ".bmp", "TIFF": ".tif", "WEBP": ".webp",
                 "PPM": ".ppm", "TGA": ".tga", "ICO": ".ico"}
IMAGE_MODES = ("1", "L", "P", "RGB", "RGBA", "LA", "I", "I;16", "F", "CMYK", "YCbCr", "PA")
IMAGE_SUFFIXES = tuple(IMAGE_FORMATS.values()) + (".jpeg", ".txt", "")


def _image_bytes(mode: str, size, fmt: str, seed: int, transparency: bool) -> bytes:
    """An image file made with PIL (PNG of the RGB version when fmt cannot hold the mode)."""
    rng = np.random.default_rng(seed)
    im = Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)).convert(mode)
    kwargs = {"transparency": 0} if transparency and mode in ("L", "P") else {}
    buf = io.BytesIO()
    try:
        im.save(buf, fmt, **kwargs)
    except (OSError, ValueError, KeyError, TypeError):
        buf = io.BytesIO()
        im.convert("RGB").save(buf, "PNG")
    return buf.getvalue()


def _mutate_bytes(draw, data: bytes) -> bytes:
    """Truncated, bytes flipped (anywhere or in the header), or garbage appended."""
    st = _st()
    data = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        action = draw(st.sampled_from(("truncate", "flip", "header", "append")))
        if action == "truncate":
            data = data[:draw(st.integers(0, len(data)))]
        elif action == "append":
            data += draw(st.binary(max_size=64))
        elif data:
            hi = min(len(data), 48) if action == "header" else len(data)
            k = draw(st.integers(0, hi - 1))
            data[k] = draw(st.integers(0, 255))
    return bytes(data[:MAX_FILE_BYTES])


def _draw_image_case(draw) -> dict:
    st = _st()
    fmt = draw(st.sampled_from(sorted(IMAGE_FORMATS)))
    data = _image_bytes(draw(st.sampled_from(IMAGE_MODES)), (draw(st.integers(1, 48)), draw(st.integers(1, 48))),
                        fmt, draw(st.integers(0, 2 ** 16)), draw(st.booleans()))
    source = draw(st.sampled_from(("intact", "mutated", "mutated", "random")))
    if source == "mutated":
        data = _mutate_bytes(draw, data)
    elif source == "random":
        data = data[:draw(st.integers(0, 16))] + draw(st.binary(max_size=512))
    suffix = IMAGE_FORMATS[fmt] if draw(st.booleans()) else draw(st.sampled_from(IMAGE_SUFFIXES))
    return {"kind": "image", "suffix": suffix, "data": data, "size": draw(st.sampled_from((None, None, 16, 224)))}


POINT_DTYPES = ("f8", "f4", "f2", "i4", "u1", "?", "c16", "<U3", "S3", "M8[s]", "f8,f8,f8")
POINT_SUFFIXES = (".ply", ".xyz", ".txt", ".csv", ".npy", ".pts", ".obj", ".off")


def _draw_points(draw) -> np.ndarray:
    st = _st()
    n = draw(st.sampled_from((0, 1, 5, 15, 16, 17, 40)))
    cols = draw(st.sampled_from((3, 3, 3, 2, 4, 6)))
    kind = draw(st.sampled_from(("normal", "normal", "same", "special", "ints")))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 16)))
    if kind == "same":
        return np.ones((n, cols))
    pts = rng.normal(size=(n, cols)) * draw(st.sampled_from((1e-9, 1.0, 1e3, 1e300)))
    if kind == "special" and pts.size:
        pts.flat[rng.integers(0, pts.size, 3)] = draw(st.sampled_from(SPECIAL_FLOATS))
    return np.rint(pts) if kind == "ints" else pts


def _npy_bytes(draw, pts: np.ndarray) -> bytes:
    st = _st()
    shape = draw(st.sampled_from(("as is", "as is", "flat", "scalar", "3d")))
    a = {"as is": pts, "flat": pts.ravel(), "scalar": np.float64(1.0), "3d": pts[..., None]}[shape]
    dtype = draw(st.sampled_from(POINT_DTYPES))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = np.asarray(a).astype(dtype)
    except (TypeError, ValueError):
        pass
    if dtype == "f8,f8,f8" and a.dtype.names is None:
        a = np.zeros(len(pts), dtype="f8,f8,f8")  # structured: what a careless export writes
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=draw(st.booleans()))
    return buf.getvalue()


def _text_bytes(draw, pts: np.ndarray, suffix: str) -> bytes:
    st = _st()
    sep = "," if suffix == ".csv" else draw(st.sampled_from((" ", "\t", ",", ";")))
    lines = [sep.join(repr(float(v)) for v in row) for row in pts]
    if suffix == ".obj":
        lines = ["# fuzz", *(f"v {line.replace(sep, ' ')}" for line in lines), "f 1 2 3"]
    elif suffix == ".off":
        lines = ["OFF", f"{len(pts)} 0 0", *(line.replace(sep, " ") for line in lines)]
    if draw(st.booleans()):  # stray text: a header, words, a short row
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(("x y z", "nan", "1 2", "#", "", "ä"))))
    return "\n".join(lines).encode("utf-8")


def _ply_bytes(draw, pts: np.ndarray) -> bytes:
    if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts):
        return _text_bytes(draw, pts, ".ply")
    encoding = draw(_st().sampled_from(("binary", "ascii")))
    with warnings.catch_warnings():  # float32 overflow of huge coordinates: the file holds inf
        warnings.simplefilter("ignore")
        return trimesh.PointCloud(pts).export(file_type="ply", encoding=encoding)


def _draw_points_case(draw) -> dict:
    st = _st()
    suffix = draw(st.sampled_from(POINT_SUFFIXES))
    pts = _draw_points(draw)
    if suffix == ".npy":
        data = _npy_bytes(draw, pts)
    elif suffix == ".ply":
        data = _ply_bytes(draw, pts)
    else:
        data = _text_bytes(draw, pts, suffix)
    source = draw(st.sampled_from(("intact", "intact", "mutated", "random")))
    if source == "mutated":
        data = _mutate_bytes(draw, data)
    elif source == "random":
        data = draw(st.binary(max_size=512))
    if draw(st.integers(0, 9)) == 0:  # a wrong, unknown or upper-case suffix
        suffix = draw(st.sampled_from(POINT_SUFFIXES + (".PLY", ".NPY", ".docx", "")))
    return {"kind": "points", "suffix": suffix, "data": data}


MESH_FORMATS = {"binary STL": ".stl", "ASCII STL": ".stl", "OBJ": ".obj", "binary PLY": ".ply",
                "ASCII PLY": ".ply", "OFF": ".off"}
MESH_SHAPES = ("box", "box", "sphere", "two boxes", "thin", "plane", "triangle", "soup", "none")


def _draw_mesh(draw) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a drawn shape, sometimes scaled to extremes, given special
    values or faces whose indices are out of range."""
    st = _st()
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 16)))
    shape = draw(st.sampled_from(MESH_SHAPES))
    if shape in ("box", "thin"):
        m = trimesh.creation.box((1.0, 0.6, 0.005 if shape == "thin" else 0.3))
    elif shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=draw(st.integers(0, 2)))
    elif shape == "two boxes":  # a part and a floating fragment that cleaning removes
        small = trimesh.creation.box((0.01, 0.01, 0.01))
        small.apply_translation((0.8, 0.0, 0.0))
        m = trimesh.util.concatenate([trimesh.creation.box((1.0, 0.6, 0.3)), small])
    elif shape == "plane":
        m = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    elif shape == "triangle":
        m = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    elif shape == "soup":  # random triangles, unmerged
        n = draw(st.integers(1, 30))
        m = trimesh.Trimesh(rng.normal(size=(3 * n, 3)), np.arange(3 * n).reshape(-1, 3), process=False)
    else:
        m = trimesh.Trimesh(rng.normal(size=(draw(st.integers(0, 20)), 3)), np.zeros((0, 3), np.int64),
                            process=False)
    vertices, faces = np.array(m.vertices, float), np.array(m.faces, np.int64)
    vertices = vertices @ trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3].T
    vertices *= draw(st.sampled_from((1.0, 1.0, 25.4, 1e-9, 1e6, 1e300)))
    if draw(st.integers(0, 4)) == 0 and vertices.size:
        vertices.flat[rng.integers(0, vertices.size, 2)] = draw(st.sampled_from(SPECIAL_FLOATS))
    if draw(st.integers(0, 4)) == 0 and faces.size:
        faces.flat[rng.integers(0, faces.size)] = draw(st.sampled_from((-1, -5, len(vertices), 10 ** 6, 2 ** 31, 0)))
    if draw(st.integers(0, 5)) == 0 and len(faces):  # duplicated faces and vertices
        faces = np.vstack([faces, faces[:draw(st.integers(1, len(faces)))]])
    return vertices, faces


def _mesh_text(fmt: str, vertices: np.ndarray, faces: np.ndarray, draw) -> bytes:
    """The mesh as an ASCII STL, OBJ, ASCII PLY or OFF written by hand (any indices)."""
    st = _st()
    num = (lambda v: repr(float(v))) if draw(st.booleans()) else (lambda v: f"{v:.6g}")
    vline = [" ".join(num(c) for c in v) for v in vertices]
    if fmt == "ASCII STL":
        ok = faces[((faces >= 0) & (faces < len(vertices))).all(1)] if len(faces) else faces
        facets = ["facet normal 0 0 0\n outer loop\n" + "".join(f"  vertex {vline[i]}\n" for i in f)
                  + " endloop\nendfacet" for f in ok]
        return "\n".join(["solid fuzz", *facets, "endsolid fuzz"]).encode()
    if fmt == "OBJ":
        relative = draw(st.booleans())
        lines = ["# fuzz", *(f"v {line}" for line in vline)]
        lines += ["f " + " ".join(str(i - len(vertices) if relative else i + 1) for i in f) for f in faces]
        return "\n".join(lines).encode()
    if fmt == "OFF":
        return "\n".join(["OFF", f"{len(vertices)} {len(faces)} 0", *vline,
                          *(f"3 {a} {b} {c}" for a, b, c in faces)]).encode()
    header = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}", "property float x", "property float y",
              "property float z", f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    return "\n".join([*header, *vline, *(f"3 {a} {b} {c}" for a, b, c in faces)]).encode() + b"\n"


def _mesh_binary(fmt: str, vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """The mesh as a binary STL or binary PLY written by hand (float32: huge values are inf)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        v32 = vertices.astype("<f4")
    if fmt == "binary STL":
        ok = faces[((faces >= 0) & (faces < len(vertices))).all(1)] if len(faces) else faces
        records = np.zeros(len(ok), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
        records["v"] = v32[ok] if len(ok) else records["v"]
        return b"fuzz".ljust(80, b" ") + np.uint32(len(ok)).tobytes() + records.tobytes()
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    rows = np.zeros(len(faces), dtype=[("k", "u1"), ("i", "<i4", 3)])
    rows["k"] = 3
    rows["i"] = np.clip(faces, -2 ** 31, 2 ** 31 - 1) if len(faces) else rows["i"]
    return header + v32.tobytes() + rows.tobytes()


def _draw_mesh_bytes(draw, fmt: str) -> bytes:
    st = _st()
    vertices, faces = _draw_mesh(draw)
    valid = bool(len(faces)) and ((faces >= 0) & (faces < len(vertices))).all()
    if valid and draw(st.booleans()):  # as trimesh writes it
        file_type = {"binary STL": "stl", "ASCII STL": "stl_ascii", "OBJ": "obj", "OFF": "off"}.get(fmt, "ply")
        kwargs = {"encoding": "ascii" if fmt == "ASCII PLY" else "binary"} if file_type == "ply" else {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                data = trimesh.Trimesh(vertices, faces, process=False).export(file_type=file_type, **kwargs)
                return data.encode() if isinstance(data, str) else data
            except (ValueError, OverflowError):
                pass
    if fmt in ("binary STL", "binary PLY"):
        return _mesh_binary(fmt, vertices, faces)
    return _mesh_text(fmt, vertices, faces, draw)


def _draw_scan_case(draw) -> dict:
    st = _st()
    fmt = draw(st.sampled_from(sorted(MESH_FORMATS)))
    data = _draw_mesh_bytes(draw, fmt)
    source = draw(st.sampled_from(("intact", "intact", "mutated", "random")))
    if source == "mutated":
        data = _mutate_bytes(draw, data)
    elif source == "random":
        data = data[:draw(st.integers(0, 16))] + draw(st.binary(max_size=512))
    suffix = MESH_FORMATS[fmt]
    if draw(st.integers(0, 9)) == 0:  # a wrong, unknown or upper-case suffix
        suffix = draw(st.sampled_from(MESH_SUFFIXES + (".STL", ".Obj", ".step", ".glb", "")))
    return {"kind": "scan", "suffix": suffix, "data": data[:MAX_FILE_BYTES],
            # mostly what goes deeper: known units and the default limit
            "units": draw(st.sampled_from(("mm",) * 6 + ("m", "in", "cm"))),
            "max_triangles": draw(st.sampled_from((2_000_000,) * 9 + (10,))), "n_points": 256,
            "seed": draw(st.integers(0, 3))}


INPUT_KINDS = ("image", "points", "scan")


def input_cases(kind: str | None = None):
    """Image, point and mesh files: made by PIL / numpy / trimesh or by hand, intact,
    mutated (truncated, bytes flipped, garbage appended) or random bytes."""
    st = _st()
    kinds = {"image": st.composite(_draw_image_case)(), "points": st.composite(_draw_points_case)(),
             "scan": st.composite(_draw_scan_case)()}
    if kind is None:
        return st.one_of(*kinds.values())
    return kinds[kind]


def cases(target: str, real_docs=()):
    """The strategy of a target's cases."""
    if target == "deepcad":
        return deepcad_cases(real_docs)
    if target == "tokens":
        return token_cases()
    if target == "features":
        return feature_cases()
    if target == "inputs":
        return input_cases()
    raise ValueError(f"unknown fuzz target {target!r}; known: {', '.join(TARGETS)}")


def shared_deepcad_dir() -> Path:
    """Where the real DeepCAD samples are (as tests/conftest.py: $IMG2CADSEQ_SHARED_DATA or
    ../shared/data beside the clone)."""
    repo = Path(__file__).resolve().parents[2]  # img2cadseq/testing/fuzzing.py -> the clone
    return Path(os.environ.get("IMG2CADSEQ_SHARED_DATA", repo.parent / "shared" / "data")) / "deepcad"


def real_deepcad_files(folder: Path | None = None) -> list[Path]:
    folder = folder or shared_deepcad_dir()
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob("*.json") if p.name != "train_val_test_split.json")
