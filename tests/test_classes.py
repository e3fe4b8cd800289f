"""Packaged assets: the BERT vocabulary and mpcat40 classes, checksum- and content-tested."""

import hashlib
from importlib import resources

from bevbert_jax.world import classes


def test_mpcat40_names_and_indices(shared_data):
    names = classes.mpcat40()
    assert len(names) == 42 and names[0] == "void" and names[41] == "unlabeled"
    assert classes.class_index("wall") == 1 and classes.class_index("misc") == 40
    src = shared_data("matterport", "mpcat40.tsv").read_bytes()
    assert resources.files("bevbert_jax").joinpath("assets/mpcat40.tsv").read_bytes() == src


def test_packaged_vocab_checksum():
    data = resources.files("bevbert_jax").joinpath("assets/bert_uncased_vocab.txt").read_bytes()
    assert hashlib.sha256(data).hexdigest() == (
        "07eced375cec144d27c900241f3e339478dec958f92fddbc551f295c992038a3"
    )
    lines = data.decode().splitlines()
    assert len(lines) == 30522
    assert lines[101] == "[CLS]" and lines[102] == "[SEP]" and lines[103] == "[MASK]"
    assert lines[0] == "[PAD]" and lines[100] == "[UNK]"
