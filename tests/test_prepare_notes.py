"""prepare.world_differences: a world made with other settings is named, not remade."""

import json

import pytest

from bevbert_jax import prepare
from bevbert_jax.config import load as config_lib
from bevbert_jax.errors import DataError


def test_a_world_of_other_settings_gets_one_note(tmp_path):
    cfg = config_lib.load_config("configs/synthetic.py", [f"data.root={tmp_path}"])
    made = config_lib.to_json_dict(cfg.world)
    (tmp_path / "world.json").write_text(json.dumps({"config": made}))
    assert prepare.world_differences(cfg, tmp_path) == []
    made["val_paths_per_house"] = 12  # an older default
    (tmp_path / "world.json").write_text(json.dumps({"config": made}))
    (note,) = prepare.world_differences(cfg, tmp_path)
    assert "world.val_paths_per_house=12 (the config: 48)" in note
    assert "make-world --world" in note and "--overwrite" in note
    (tmp_path / "world.json").write_text("{not json")
    assert prepare.world_differences(cfg, tmp_path) == []


def test_a_world_made_before_its_vocab_gets_one(tmp_path):
    cfg = config_lib.load_config("configs/synthetic.py", [f"data.root={tmp_path}"])
    (tmp_path / "world.json").write_text(json.dumps({"config": config_lib.to_json_dict(cfg.world)}))
    for d, name in (("R2R", "R2R"), ("REVERIE", "REVERIE")):
        (tmp_path / d).mkdir()
        for split in ("train", "val_seen", "val_unseen"):
            text = {"train": "Walk to the sofa.", "val_seen": "Stop.", "val_unseen": "Turn left"}
            recs = [{"instructions": [text[split] if d == "R2R" else "Find the lamp"]}]
            (tmp_path / d / f"{name}_{split}.json").write_text(json.dumps(recs))
    notes = []
    prepare.ensure_world(cfg, progress=False, say=notes.append)
    (note,) = notes
    assert "writing the world's word pieces" in note
    words = (tmp_path / "vocab.txt").read_text().split()
    assert words[5:] == [".", "find", "lamp", "left", "sofa", "stop", "the", "to", "turn", "walk"]
    notes.clear()
    prepare.ensure_world(cfg, progress=False, say=notes.append)
    assert notes == []  # written once
    (tmp_path / "vocab.txt").unlink()
    (tmp_path / "REVERIE" / "REVERIE_train.json").write_text("{cut")
    with pytest.raises(DataError, match=r"REVERIE_train.json: cannot read the world's instr"):
        prepare.ensure_world(cfg, progress=False, say=notes.append)
    assert not (tmp_path / "vocab.txt").exists()
