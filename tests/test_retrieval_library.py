"""The retrieval library (`runs.retrieval`): what the retrieval baseline and the product's
retrieved candidates search, written from a condition bank and the data's programs."""
import numpy as np
import pytest
import torch

from img2cadseq.config import ConfigError
from img2cadseq.runs.retrieval import RetrievalLibrary, load_retrieval_library


def _bank(path, ids, splits, z, sources=("points", "points", "view0")):
    np.savez(path, ids=np.array(ids), splits=np.array(splits), z=np.asarray(z, np.float32),
             sources=np.array(list(sources)))
    return path


def test_from_bank_keeps_training_parts_with_a_program_and_averages_their_truth_draws(tmp_path):
    # rows: a (train), b (val), c (train, no program), d (train); draws (truth, truth, a view)
    z = np.array([[[1, 0], [1, 0.2], [0, 9]],      # a: truth mean (1, 0.1); the view is ignored
                  [[0, 1], [0, 1], [0, 1]],
                  [[1, 1], [1, 1], [1, 1]],
                  [[-1, 0], [-1, 0], [5, 5]]])
    bank = _bank(tmp_path / "bank.npz", ["a", "b", "c", "d"], ["train", "val", "train", "train"], z)
    lib = RetrievalLibrary.from_bank(bank, {"a": '{"p": "a"}', "b": '{"p": "b"}', "d": '{"p": "d"}'})
    assert lib.ids == ["a", "d"] and lib.programs == ['{"p": "a"}', '{"p": "d"}']
    expected = torch.nn.functional.normalize(torch.tensor([[1, 0.1], [-1, 0.0]]), dim=-1)
    torch.testing.assert_close(lib.embeddings, expected)


def test_nearest_by_cosine_and_a_saved_library_reads_back_the_same(tmp_path):
    emb = np.eye(4, dtype=np.float32)
    programs = ['{"x": "é"}', "{}", '{"long": "' + "z" * 5000 + '"}', '{"y": 1}']  # widths differ, UTF-8
    lib = RetrievalLibrary([f"m{i}" for i in range(4)], torch.from_numpy(emb), programs)
    query = torch.tensor([0.1, 0.2, 3.0, 1.0])
    hits = lib.nearest(query, 2)
    assert [row for row, _ in hits] == [2, 3]
    assert hits[0][1] == pytest.approx(3.0 / float(query.norm()), rel=1e-5)
    assert len(lib.nearest(query[None], 10)) == 4  # at most the library
    (tmp_path / "align").mkdir()
    lib.save(tmp_path / "align" / "retrieval.npz")
    back = load_retrieval_library(tmp_path)
    assert back.ids == lib.ids and back.programs == programs
    torch.testing.assert_close(back.embeddings, lib.embeddings)
    # stored as bytes and offsets, not a string array as wide as the longest program
    assert (tmp_path / "align" / "retrieval.npz").stat().st_size < 4 * 5000


def test_a_missing_or_broken_library(tmp_path):
    assert load_retrieval_library(tmp_path) is None  # a run without one reconstructs from generated parts only
    (tmp_path / "align").mkdir()
    (tmp_path / "align" / "retrieval.npz").write_bytes(b"not an npz")
    with pytest.raises(ConfigError, match="not a retrieval library"):
        load_retrieval_library(tmp_path)
    with pytest.raises(ConfigError, match="no training model with a program"):
        RetrievalLibrary.from_bank(_bank(tmp_path / "b.npz", ["a"], ["val"], np.zeros((1, 3, 2))), {"a": "{}"})
