"""The run-folder layer: a planted pickle in a shared run folder is refused, never run."""
import pickle

import pytest
import torch

from img2cadseq.config import ConfigError
from img2cadseq.runs.layout import RunLayout
from img2cadseq.models.diffusion import load_diffusion
from img2cadseq.plainfile import load_plain


class _Payload:
    """Unpickling this writes a file: the proof that a loader ran foreign code."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_a_pickled_object_in_an_export_is_refused_and_never_runs(tmp_path, capsys):
    layout = RunLayout(tmp_path / "run")
    layout.diffusion.mkdir(parents=True)
    marker = tmp_path / "pwned"
    with open(layout.diffusion_model, "wb") as f:
        pickle.dump({"kind": "diffusion", "payload": _Payload(str(marker))}, f)
    with pytest.raises(ConfigError, match="not a plain torch export"):
        load_diffusion(layout.diffusion_model)
    assert not marker.exists()
    # the same through the command line: one line, exit 2, and still no payload
    import numpy as np
    np.save(tmp_path / "c.npy", np.random.default_rng(0).normal(size=(64, 3)))
    # in this process, where _Payload is importable (a fresh interpreter could not even unpickle it)
    from conftest import main_in_process
    from img2cadseq.cli import main
    r = main_in_process(main, ["reconstruct", "--points", str(tmp_path / "c.npy"), "-o", str(tmp_path / "o.step"),
                               "--checkpoint", str(layout.root)], capsys)
    assert r.returncode == 2 and "not a plain torch export" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not marker.exists()


def test_plain_exports_load(tmp_path):
    path = tmp_path / "x.pt"
    torch.save({"kind": "x", "config": {"a": 1, "b": [1.5, "s"]}, "state_dict": {"w": torch.ones(2)}}, path)
    assert load_plain(path)["config"] == {"a": 1, "b": [1.5, "s"]}


def test_export_ships_weights_and_metadata_only(demo_run, tmp_path):
    """jobs/export_model.py: the inference files only, each plain; an optimiser's state in
    a run's model.pt stays behind; the export reconstructs like the run."""
    import hashlib
    import json
    import shutil

    import numpy as np

    from img2cadseq.pipeline.reconstructor import Reconstructor
    from img2cadseq.runs.export import EXPORT_KEYS, export_run
    from img2cadseq.runs.layout import SHIPPED_FILES
    run, _ = demo_run
    src = tmp_path / "run"
    for name in SHIPPED_FILES:
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run / name, src / name)
    state = load_plain(src / "diffusion" / "model.pt")
    torch.save({**state, "optimizer": {"exp_avg": torch.zeros(3)}}, src / "diffusion" / "model.pt")
    manifest = export_run(src, tmp_path / "shipped")
    out = tmp_path / "shipped"
    assert set(manifest["files"]) == set(SHIPPED_FILES)
    assert "optimizer" not in load_plain(out / "diffusion" / "model.pt")
    on_disk = json.loads((out / "MANIFEST.json").read_text())
    for name, entry in on_disk["files"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == entry["sha256"]
    assert not (out / "tokens" / "tokens.npz").exists() and not list(out.rglob("checkpoint*"))
    # no path of this machine travels in an exported file's metadata
    for name in SHIPPED_FILES:
        if name.endswith(".pt"):
            assert not _absolute_paths({k: v for k, v in load_plain(out / name).items() if k != "state_dict"}), name
        elif name.endswith(".json"):
            assert not _absolute_paths(json.loads((out / name).read_text())), name
    cloud = np.random.default_rng(0).normal(size=(256, 3)).astype(np.float32) * 0.3
    a = Reconstructor(src, steps=3, fit=False).reconstruct_cloud(cloud, 2, seed=1)
    b = Reconstructor(out, steps=3, fit=False).reconstruct_cloud(cloud, 2, seed=1)
    assert [c.tokens for c in a.candidates] == [c.tokens for c in b.candidates]
    # decoded by the same tokenizer: its residual codebooks travel with the export
    assert [(c.valid, c.reason, c.chamfer) for c in a.candidates] == [(c.valid, c.reason, c.chamfer) for c in b.candidates]
    for level in ("eb", "sp", "cc"):
        assert load_plain(out / f"vqvae/{level}/model.pt").keys() == (
            load_plain(src / f"vqvae/{level}/model.pt").keys() & EXPORT_KEYS), level
    with pytest.raises(ConfigError, match="not a fully trained run"):
        export_run(tmp_path / "nothing", tmp_path / "x")


def test_a_diffusion_truth_share_outside_0_1_names_the_key():
    from img2cadseq.train.config import apply_overrides, diffusion_profile
    with pytest.raises(ConfigError, match="truth_share must be in"):
        apply_overrides(diffusion_profile("cpu"), {"truth_share": 1.5})
    assert apply_overrides(diffusion_profile("cpu"), {"truth_share": None}).truth_share is None


def _absolute_paths(value) -> list[str]:
    if isinstance(value, dict):
        return [p for v in value.values() for p in _absolute_paths(v)]
    if isinstance(value, (list, tuple)):
        return [p for v in value for p in _absolute_paths(v)]
    return [value] if isinstance(value, str) and value.startswith("/") else []


def test_portable_paths_are_relative_to_the_run_or_a_name(tmp_path):
    from img2cadseq.runs.layout import portable_paths
    run = tmp_path / "run"
    got = portable_paths({"a": str(run / "image2points_base" / "model.pt"), "b": ["/elsewhere/x/model.pt", 3],
                          "c": "relative/path", "d": None}, run)
    assert got == {"a": "image2points_base/model.pt", "b": ["model.pt", 3], "c": "relative/path", "d": None}
