"""Corrupted real files never escape as anything but a typed CADError."""
import copy
import json
import random

import pytest

from conftest import deepcad_files, needs_deepcad
from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.cad.errors import CADError
from img2cadseq.encoding.hierarchy import decode_program, encode_program

BAD_VALUES = [float("nan"), float("inf"), 1e300, -1.0, 0.0, "x", None, [], {}, 1e-12, 5]


def _paths(node, prefix=()):
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


def _mutate(data, rng):
    d = copy.deepcopy(data)
    for _ in range(rng.randint(1, 3)):
        path = rng.choice(list(_paths(d)) or [()])
        if not path:
            continue
        try:
            parent = d
            for k in path[:-1]:
                parent = parent[k]
            if rng.random() < 0.3:
                del parent[path[-1]]
            else:
                parent[path[-1]] = rng.choice(BAD_VALUES)
        except (KeyError, IndexError, TypeError):
            pass
    return d


@needs_deepcad
@pytest.mark.parametrize("path", deepcad_files(), ids=lambda p: p.stem)
def test_mutated_files_raise_only_cad_errors(path):
    rng = random.Random(path.stem)
    data = json.loads(path.read_text())
    for _ in range(40):
        try:
            program = program_from_deepcad(_mutate(data, rng))
            kernel.solid_info(kernel.compile_program(program))
            decode_program(encode_program(program))
        except CADError as e:
            assert "\n" not in str(e)
