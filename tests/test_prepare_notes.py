"""prepare.world_differences: a world made with other settings is named, not remade."""

import json

from bevbert_jax import config_lib, prepare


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
