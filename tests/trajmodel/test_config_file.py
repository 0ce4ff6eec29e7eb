"""`trajmodel train --config run.toml`: the file's keys are the options' names, options given on the command line
override it, the resolved config is saved in the run, and TrainConfig is the one source of every default (the
CLI passes only what was given)."""

from __future__ import annotations

import json
from dataclasses import MISSING, fields

import pytest
from typer.testing import CliRunner

from trajmodel.cli import app
from trajmodel.options import ConfigFileError, read_config_file, train_defaults
from trajmodel.train import TrainConfig


def test_the_defaults_shown_by_the_cli_are_train_configs_own():
    expected = {}
    for f in fields(TrainConfig):
        if f.default is not MISSING:
            expected[f.name] = f.default
        elif f.default_factory is not MISSING:
            expected[f.name] = f.default_factory()
    assert train_defaults() == expected
    res = CliRunner().invoke(app, ["train", "--help"], terminal_width=250)
    assert f"Default: {TrainConfig.batch_size}." in res.output and f"Default: {TrainConfig.patience}." in res.output


def test_read_config_file_accepts_option_and_field_names(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('model = "sta-lstm"\nbatch-size = 64\nlr = 0.01\nbudget_s = 5\ncompile = false\n'
                    'clip = 5.0\n[option]\ngrid = "conv"\n')
    assert read_config_file(path) == {"model": "sta-lstm", "batch_size": 64, "lr": 0.01, "budget_s": 5,
                                      "compile": False, "clip": 5.0, "model_options": {"grid": "conv"}}


@pytest.mark.parametrize("text, message", [
    ('batch_size = "big"\n', "key 'batch_size' must be int, not 'big'"),
    ("lr = true\n", "key 'lr' must be float, not True"),
    ("learning_rate = 0.1\n", "unknown key 'learning_rate'; expected one of"),
    ("resume = true\n", "key 'resume' is not a training setting"),
    ("batch_size = 64\nbatch-size = 32\n", "which an earlier key already set"),
    ("lr = \n", "not valid TOML: Invalid value (at line 1, column 6)"),
    ("option = 3\n", "key 'option' must be dict, not 3"),
])
def test_a_bad_config_file_is_one_clear_error_naming_the_file(tmp_path, text, message):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(ConfigFileError, match="--config .*run.toml: ") as err:
        read_config_file(path)
    assert message in str(err.value)
    res = CliRunner().invoke(app, ["train", "--config", str(path), "--warehouse", str(tmp_path / "wh")])
    assert res.exit_code == 1 and message in " ".join(res.output.split()) and "Traceback" not in res.output
    assert not (tmp_path / "wh").exists()


def test_missing_file_and_missing_model(tmp_path):
    res = CliRunner().invoke(app, ["train", "--config", str(tmp_path / "none.toml")])
    assert res.exit_code == 1 and "cannot be read" in res.output
    (tmp_path / "run.toml").write_text("epochs = 1\n")
    res = CliRunner().invoke(app, ["train", "--config", str(tmp_path / "run.toml")])
    assert res.exit_code == 1 and "--model is required" in res.output


def test_train_with_a_config_file_and_overrides(sim_warehouse, tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('model = "naive-lstm"\nepochs = 1\nmax-samples = 256\nbatch_size = 64\nseed = 3\nlr = 0.005\n'
                    'device = "cpu"\n')
    res = CliRunner().invoke(app, ["train", "--config", str(path), "--warehouse", str(sim_warehouse),
                                   "--batch-size", "32", "--run-id", "from-file", "--no-progress"])
    assert res.exit_code == 0, res.output
    saved = json.loads((sim_warehouse / "models" / "from-file" / "config.json").read_text())
    assert saved["model"] == "naive-lstm" and saved["epochs"] == 1 and saved["max_samples"] == 256
    assert saved["batch_size"] == 32  # the command line wins over the file
    assert saved["seed"] == 3 and saved["lr"] == 0.005 and saved["device"] == "cpu"
    assert saved["model_options"] == {}
    assert saved["patience"] == TrainConfig.patience and saved["clip"] == TrainConfig.clip  # TrainConfig's defaults


def test_the_benchmark_defaults_shown_by_the_cli_are_the_modules_own():
    from trajmodel import benchmark, cli

    assert cli.DEFAULT_BUDGET_MIN == benchmark.DEFAULT_BUDGET_MIN == benchmark.BenchmarkConfig.budget_min
    assert cli.DEFAULT_SEEDS == benchmark.DEFAULT_SEEDS == benchmark.BenchmarkConfig.seeds
    with pytest.raises(LookupError, match="defines no constant NOPE"):
        cli.module_constant("benchmark.py", "NOPE")
