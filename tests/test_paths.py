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
    from sssjax.io.run import find_dataset

    moved = tmp_path / "moved"
    (moved / "run").mkdir(parents=True)
    (moved / "dataset").mkdir()
    (moved / "dataset" / "dataset.json").write_text(json.dumps({}))
    gone = str(tmp_path / "old-place" / "dataset")
    assert find_dataset(moved / "run", gone) == moved / "dataset"
    with pytest.raises(FileNotFoundError, match=r"config\.json: the run's dataset .*nothere"):
        find_dataset(moved / "run", str(tmp_path / "nothere"))


def test_config_overrides_set_existing_keys_with_their_types():
    """--config.SECTION.KEY=VALUE sets existing keys (literals parsed, ints accepted for floats,
    tuples kept tuples); an unknown key or a value of another type is an error naming it."""
    from sssjax.config import apply_overrides, load_config

    c = apply_overrides(
        load_config("paper:smoke"),
        ["--config.train.steps=7", "--config.optim.lr=1", "--config.model.features=(8, 16)", "--config.loss.name=msle"],
    )
    assert (c.train.steps, c.optim.lr, c.model.features, c.loss.name) == (7, 1.0, (8, 16), "msle")
    with pytest.raises(ValueError, match=r"--config\.train\.step=3: config has no 'train\.step'"):
        apply_overrides(c, ["--config.train.step=3"])
    with pytest.raises(ValueError, match=r"train\.steps is int \(7\), got str"):
        apply_overrides(c, ["--config.train.steps=many"])


def test_cli_passes_overrides_to_train_only(tmp_path, capsys, monkeypatch):
    """`sssjax decode ... --config.x=1` is refused by the parser (overrides are for train and
    demo); `sssjax train --config paper:smoke --config.train.nosuch=1` names the key, exit 2."""
    import os

    from sssjax.cli import main

    # JAX already runs here: keep main() from setting XLA_FLAGS for later subprocesses.
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1")
    with pytest.raises(SystemExit) as e:
        main(["decode", str(tmp_path), "--out", str(tmp_path / "o"), "--config.train.steps=1"])
    assert e.value.code == 2
    code = main(["train", "--config", "paper:smoke", "--workdir", str(tmp_path / "w"), "--config.train.nosuch=1"])
    assert code == 2 and "train.nosuch" in capsys.readouterr().err


def test_an_installed_package_carries_its_configs(tmp_path):
    """What `pip install <checkout>` puts in site-packages (setuptools' build_py from
    pyproject.toml, the wheel's contents) holds experiments/ with paper.py, common.py and the rig
    files, and from there `paper:smoke` loads in a fresh interpreter run in an empty folder (a
    wheel without them made `sssjax demo` fail outside a checkout)."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(repo / name, src / name)
    for pkg in ("sssjax", "hw", "experiments"):
        shutil.copytree(repo / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    lib = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-c", "import setuptools; setuptools.setup()", "build_py", "--build-lib", str(lib)],
        cwd=src,
        check=True,
        capture_output=True,
    )
    for f in ("experiments/paper.py", "experiments/common.py", "experiments/rigs/virtual.yaml", "hw/acquire.py"):
        assert (lib / f).is_file(), f
    empty = tmp_path / "empty"
    empty.mkdir()
    code = "import sssjax.config as c; c.load_config('paper:smoke'); print(c.experiments_dir())"
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=empty,
        env={"PYTHONPATH": str(lib), "PATH": ""},
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and r.stdout.strip() == str(lib / "experiments"), r.stderr
