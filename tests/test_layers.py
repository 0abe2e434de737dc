"""The import rule of docs/design.md, checked from the import graph: a module imports its
own room or the rooms on the floors below, never a room beside or above it, and no two
modules import each other, directly or round a circle (function-body imports count)."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("img2cadseq", "serve")


def floors() -> list[list[str]]:
    """The floors, bottom first, as docs/design.md writes them: a table row per floor,
    its rooms in backticks."""
    text = (REPO / "docs" / "design.md").read_text()
    table = text.split("<!-- floors -->")[1]
    out = []
    for line in table.splitlines():
        if re.match(r"\|\s*\d+\s*\|", line):
            out.append(re.findall(r"`([\w.]+)`", line.split("|")[2]))
    return out


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def imports(path: Path, known: dict) -> set[str]:
    """The project modules a file imports anywhere in it (a name imported from a package
    that is itself a module counts as that module)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (the project imports absolutely)"
            names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        else:
            continue
        for name in names:
            parts = name.split(".")
            while parts and ".".join(parts) not in known:
                parts.pop()
            if parts:
                out.add(".".join(parts))
    return out


def room_of(module: str, rooms: list[str]) -> str:
    """The most specific room a module lies in (`img2cadseq.cad.kernel` -> `img2cadseq.cad`)."""
    best = [r for r in rooms if module == r or module.startswith(r + ".")]
    assert best, f"{module}: in no room of docs/design.md (add it to a floor)"
    return max(best, key=len)


def wrong_imports(graph: dict[str, set[str]], floor_list: list[list[str]]) -> list[str]:
    """Every import of `graph` that goes to a room beside or above its own."""
    levels = {room: i for i, floor in enumerate(floor_list) for room in floor}
    rooms = list(levels)
    wrong = []
    for module, targets in sorted(graph.items()):
        src = room_of(module, rooms)
        for target in sorted(targets):
            dst = room_of(target, rooms)
            if dst != src and levels[dst] >= levels[src]:
                wrong.append(f"{module} imports {target} ({dst} is on floor {levels[dst] + 1}, "
                             f"{src} on {levels[src] + 1})")
    return wrong


def circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph` (its modules in order, the first repeated), or None."""
    state: dict[str, int] = {}

    def visit(m, path):
        state[m] = 1
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                return path[path.index(t):] + [t]
            if t not in state:
                found = visit(t, path + [t])
                if found:
                    return found
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m, [m])
            if found:
                return found
    return None


@pytest.fixture(scope="module")
def graph():
    known = modules()
    return {m: imports(p, known) - {m} for m, p in known.items()}


def test_design_lists_floors():
    got = floors()
    assert len(got) >= 8 and all(got), got
    rooms = [r for f in got for r in f]
    assert len(rooms) == len(set(rooms)), "a room on two floors"


def test_no_import_up_or_sideways(graph):
    wrong = wrong_imports(graph, floors())
    assert not wrong, "\n".join(wrong)


def test_no_circle(graph):
    found = circle(graph)
    assert found is None, "import circle: " + " -> ".join(found)


INFERENCE = ("img2cadseq.pipeline", "img2cadseq.runs", "img2cadseq.models", "serve")


def named_modules(path: Path) -> set[str]:
    """The project modules a file names in a string: a preload list's "img2cadseq.x.y", an
    isolated call's "img2cadseq.x.y:function" (what an import graph does not see)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = re.fullmatch(r"((?:img2cadseq|serve)(?:\.\w+)+)(?::\w+)?", node.value)
            if m:
                out.add(m.group(1))
    return out


def test_inference_never_imports_training_or_evaluation(graph):
    """The product (the pipeline, the server, the run loaders) loads trained stages through
    `runs`, never through `train/`, and ranks with `geometry`, never `eval/`: training and
    evaluation code stay out of a serving process, its isolated children included (a
    module named in a string, as a preload list does, counts as imported)."""
    named = {m: named_modules(p) for m, p in modules().items()}
    wrong = [f"{m} imports {t}" for m in sorted(graph) for t in sorted(graph[m] | named[m])
             if m.startswith(INFERENCE) and t.startswith(("img2cadseq.train", "img2cadseq.eval"))]
    assert not wrong, "\n".join(wrong)


def test_the_chain_passes_through_the_same_steps_from_the_ingress_and_from_reconstruct(graph):
    """One chain: the reconstructor and the server's deployments import the step functions
    of `pipeline.chain` and none of the per-candidate work beneath them (`candidates`'
    evaluate/fit), so neither can chain the steps its own way."""
    text = {m: modules()[m].read_text() for m in ("img2cadseq.pipeline.reconstructor", "serve.deployments",
                                                  "serve.app")}
    # the reconstructor compiles through CandidateSampler.compile_and_rank, which is compile_isolated per
    # candidate (the step CompileRank hosts)
    assert "compile_and_rank(" in text["img2cadseq.pipeline.reconstructor"]
    assert "compile_isolated(self.worker" in modules()["img2cadseq.pipeline.chain"].read_text()
    for step in ("compile_isolated", "sample"):
        assert step in text["serve.deployments"], step
    assert "sample(" in text["img2cadseq.pipeline.reconstructor"]
    for step in ("prepare_cloud", "candidate_jobs", "fit_jobs", "apply_fits", "rank("):
        assert step in text["serve.app"], step
    for m in text:
        assert "evaluate_candidate" not in text[m] and "fit_candidate(" not in text[m], m
        assert "img2cadseq.pipeline.chain" in graph[m], m


def test_only_orchestration_imports_training(graph):
    """`train/` is imported by the rooms that launch training and nothing else: a sweep's
    trials, the `img2cadseq train` and `evaluate --baselines` commands (docs/design.md)."""
    orchestration = ("img2cadseq.sweep", "img2cadseq.commands")
    wrong = [f"{m} imports {t}" for m, ts in sorted(graph.items()) for t in sorted(ts)
             if t.startswith("img2cadseq.train") and not m.startswith(("img2cadseq.train",) + orchestration)]
    assert not wrong, "\n".join(wrong)


def test_package_root_holds_entry_points_and_ground_floor():
    ground = set(floors()[0] + floors()[1] + floors()[-1])
    loose = {module_name(p) for p in (REPO / "img2cadseq").glob("*.py")}
    assert loose <= ground, sorted(loose - ground)


def test_the_checks_catch_what_they_are_for():
    """Known answers on made-up graphs: an import up, one sideways, a circle, a clean one."""
    fl = [["img2cadseq.config"], ["img2cadseq.cad"], ["img2cadseq.eval", "img2cadseq.train"]]
    assert wrong_imports({"img2cadseq.cad.kernel": {"img2cadseq.eval.metrics"}}, fl) == [
        "img2cadseq.cad.kernel imports img2cadseq.eval.metrics (img2cadseq.eval is on floor 3, "
        "img2cadseq.cad on 2)"]
    assert len(wrong_imports({"img2cadseq.train.cli": {"img2cadseq.eval.dataset"}}, fl)) == 1
    assert wrong_imports({"img2cadseq.eval.a": {"img2cadseq.eval.b", "img2cadseq.cad.kernel",
                                                "img2cadseq.config"}}, fl) == []
    assert circle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert named_modules(REPO / "img2cadseq" / "isolated.py") >= {"img2cadseq.pipeline.chain"}
    assert circle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
