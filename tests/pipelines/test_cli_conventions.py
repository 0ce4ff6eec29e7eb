"""Both CLIs follow their ecosystem's conventions: every option with a fixed set of values is a choice (checked,
listed in --help, completed by the shell), the choices are the libraries' own, shell completion is on, and
--version prints the installed package's version."""

from __future__ import annotations

import os
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines import cli as ngsim_cli
from pipelines.download import SOURCES
from pipelines.sqlshell import OUT_FORMATS, STDOUT_FORMATS
from pipelines.synth.writers import FORMATS
from trajmodel import cli as trajmodel_cli
from trajmodel import options
from trajmodel.benchmark import RECIPES
from trajmodel.data import PROTOCOL_FUT_FRAMES
from trajmodel.models import MODELS
from trajmodel.train import SCHEDULERS

BIN = Path(sys.executable).parent


def values(enum) -> list[str]:
    return [m.value for m in enum]


def test_the_choices_are_the_libraries_own():
    assert values(ngsim_cli.SynthFormat) == list(FORMATS)
    assert values(ngsim_cli.DownloadSource) == list(SOURCES)
    assert set(values(ngsim_cli.SqlFormat)) == set(STDOUT_FORMATS) | set(OUT_FORMATS)
    assert values(options.Model) == list(MODELS)
    assert values(options.Protocol) == list(PROTOCOL_FUT_FRAMES)
    assert values(options.Scheduler) == list(SCHEDULERS)
    assert values(options.Recipe) == list(RECIPES)
    assert values(options.Split) == ["train", "val", "test"]


@pytest.mark.parametrize("app, args, bad", [
    (trajmodel_cli.app, ["train", "--model", "lstm9000"], "lstm9000"),
    (trajmodel_cli.app, ["train", "--model", "cv", "--device", "tpu"], "tpu"),
    (trajmodel_cli.app, ["train", "--model", "cv", "--protocol", "five"], "five"),
    (trajmodel_cli.app, ["evaluate", "--run", "r", "--split", "holdout"], "holdout"),
    (trajmodel_cli.app, ["compare", "--protocol", "xx"], "xx"),
    (trajmodel_cli.app, ["benchmark", "--recipe", "slow"], "slow"),
    (trajmodel_cli.app, ["benchmark", "--sample-set", "some"], "some"),
    (ngsim_cli.app, ["synth", "--format", "xlsx"], "xlsx"),
    (ngsim_cli.app, ["download", "--raw", "r", "--source", "kaggle"], "kaggle"),
    (ngsim_cli.app, ["sql", "select 1", "--format", "xml"], "xml"),
])
def test_a_value_outside_the_choices_is_refused_before_anything_runs(app, args, bad, tmp_path):
    res = CliRunner().invoke(app, [*args[:1], *args[1:]], catch_exceptions=False)
    assert res.exit_code == 2, res.output
    assert f"'{bad}' is not one of" in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("command, name", [("ngsim", "ngsim"), ("trajmodel", "trajmodel")])
def test_version_and_shell_completion(command, name):
    res = subprocess.run([str(BIN / command), "--version"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout == f"{name} {version('ngsim-warehouse')}\n", res
    help_text = subprocess.run([str(BIN / command), "--help"], capture_output=True, text=True, timeout=120).stdout
    assert "--install-completion" in help_text and "--version" in help_text


@pytest.mark.parametrize("words, expected", [
    ("ngsim sql --format ", ["table", "csv", "json", "markdown", "parquet"]),
    ("ngsim synth --format ", list(FORMATS)),
    ("trajmodel train --model ", list(MODELS)),
    ("trajmodel evaluate --device ", ["auto", "cpu", "cuda"]),
])
def test_bash_completion_offers_the_choices(words, expected):
    command = words.split()[0]
    env = {**os.environ, f"_{command.upper()}_COMPLETE": "complete_bash", "COMP_WORDS": words,
           "COMP_CWORD": str(len(words.split()))}
    res = subprocess.run([str(BIN / command)], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == expected
