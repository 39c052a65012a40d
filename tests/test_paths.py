"""Nothing depends on the working directory: configs resolve by name, runs find their dataset."""

from __future__ import annotations

import json

import pytest


def test_configs_load_by_name_from_any_folder(tmp_path, monkeypatch):
    """From an unrelated working directory, `paper:smoke`, `paper.py` and `experiments/paper.py`
    load the same config; an unknown name names both places looked in."""
    from sssjax.config import experiments_dir, load_config

    monkeypatch.chdir(tmp_path)
    a = load_config("paper:smoke")
    b = load_config("experiments/paper.py:smoke")
    c = load_config(str(experiments_dir() / "paper.py") + ":smoke")
    assert a.to_json_best_effort() == b.to_json_best_effort() == c.to_json_best_effort()
    with pytest.raises(FileNotFoundError, match=r"nosuch: config file not found.*experiments"):
        load_config("nosuch")


def test_a_run_moved_with_its_dataset_finds_it(tmp_path):
    """A run whose recorded (absolute) dataset path is gone finds the dataset folder of the same
    name beside it (the demo's runs/demo/{run,dataset} copied elsewhere); a run whose dataset is
    nowhere is an error naming config.json and every place looked in."""
    from sssjax.jobs.relight import find_dataset

    moved = tmp_path / "moved"
    (moved / "run").mkdir(parents=True)
    (moved / "dataset").mkdir()
    (moved / "dataset" / "dataset.json").write_text(json.dumps({}))
    gone = str(tmp_path / "old-place" / "dataset")
    assert find_dataset(moved / "run", gone) == moved / "dataset"
    with pytest.raises(FileNotFoundError, match=r"config\.json: the run's dataset .*nothere"):
        find_dataset(moved / "run", str(tmp_path / "nothere"))
