"""The fixed choices of the `trajmodel` options, and `trajmodel train --config run.toml`; imports no torch, so
that the CLI starts fast.

- The enums (:class:`Model`, :class:`Device`, ...) make typer offer and check the values (and complete them in
  the shell). :data:`MODEL_NAMES` must equal the keys of :data:`trajmodel.models.MODELS` (a test checks it).
- :func:`train_defaults` reads the defaults of :class:`trajmodel.train.TrainConfig` from its source (without
  importing torch), so the CLI shows them in --help but never carries a copy: `trajmodel train` passes only the
  options given (in the file or on the command line) to TrainConfig, whose defaults fill the rest.
- :func:`read_config_file`: a TOML file whose keys are the options of `trajmodel train` (``batch_size`` or
  ``batch-size``; ``option`` or ``model_options`` as a table) or the other TrainConfig fields (``clip``,
  ``plateau_factor``, ``plateau_patience``). Options given on the command line override the file; the resolved
  config is saved in the run folder (``config.json``).
"""

from __future__ import annotations

import ast
import tomllib
from enum import Enum
from pathlib import Path

MODEL_NAMES = ("hybrid", "sta-lstm", "cs-lstm", "cs-lstm-m", "sa-lstm", "naive-lstm", "cv", "physics-notebook")
"""The keys of trajmodel.models.MODELS, in its order."""

Model = Enum("Model", {name: name for name in MODEL_NAMES}, type=str)
Model.__doc__ = "A model name (see `trajmodel models`)."


class Device(str, Enum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Protocol(str, Enum):
    sta = "sta"
    cs = "cs"


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


class Scheduler(str, Enum):
    none = "none"
    exponential = "exponential"
    plateau = "plateau"


class Amp(str, Enum):
    auto = "auto"
    on = "on"
    off = "off"


class Recipe(str, Enum):
    quick = "quick"
    reference = "reference"


class SampleSet(str, Enum):
    all = "all"
    sta_eval = "sta-eval"


TRAIN_SOURCE = Path(__file__).with_name("train.py")
KEY_ALIASES = {"option": "model_options", "compile_model": "compile"}
"""Option (parameter) names of `trajmodel train` that differ from the TrainConfig field they set."""
NOT_SETTINGS = {"config": "the file cannot name another file", "resume": "pass --resume on the command line",
                "nproc": "pass --nproc on the command line", "progress": "pass --no-progress on the command line"}


UNKNOWN = object()
"""A default that is not a literal (the CLI shows none for it)."""


class ConfigFileError(ValueError):
    """A --config file that cannot be read, or a key or value it should not have."""


def _train_config_fields() -> dict[str, tuple[str, object]]:
    """``{field: (annotation text, default or Ellipsis when required)}`` of TrainConfig, read from its source."""
    tree = ast.parse(TRAIN_SOURCE.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "TrainConfig")
    out = {}
    for node in cls.body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            default: object = ...
            if isinstance(node.value, ast.Call):  # field(default_factory=dict | list)
                factory = next((k.value for k in node.value.keywords if k.arg == "default_factory"), None)
                default = {"dict": {}, "list": []}.get(getattr(factory, "id", None), UNKNOWN)
            elif node.value is not None:
                try:
                    default = ast.literal_eval(node.value)
                except ValueError:  # a name or an expression: not shown (the test of one source flags it)
                    default = UNKNOWN
            out[node.target.id] = (ast.unparse(node.annotation), default)
    return out


def module_constant(module_file: str, name: str) -> object:
    """The literal value of the module-level constant ``name`` of ``trajmodel/<module_file>``, read from its
    source (so the CLI shows e.g. trajmodel.benchmark.DEFAULT_BUDGET_MIN without importing torch)."""
    tree = ast.parse(TRAIN_SOURCE.with_name(module_file).read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == name for t in node.targets):
            return ast.literal_eval(node.value)
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == name:
            return ast.literal_eval(node.value)
    raise LookupError(f"trajmodel/{module_file} defines no constant {name}")


def train_defaults() -> dict[str, object]:
    """``{field: default}`` of every TrainConfig field with a literal default (read from trajmodel/train.py)."""
    return {k: d for k, (_, d) in _train_config_fields().items() if d is not ... and d is not UNKNOWN}


def _type_ok(annotation: str, value: object) -> bool:
    kinds = {a.strip() for a in annotation.split("|")}
    if isinstance(value, bool):
        return "bool" in kinds
    return ((isinstance(value, int) and ("int" in kinds or "float" in kinds))
            or (isinstance(value, float) and "float" in kinds)
            or (isinstance(value, str) and "str" in kinds)
            or (isinstance(value, dict) and "dict" in kinds))


def read_config_file(path: Path) -> dict[str, object]:
    """``{TrainConfig field: value}`` of a TOML config file; ConfigFileError naming the file and the key (or the
    line and column of a TOML syntax error) for anything else."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigFileError(f"--config {path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigFileError(f"--config {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(f"--config {path}: not valid TOML: {exc}") from None
    fields = _train_config_fields()
    out: dict[str, object] = {}
    for key, value in data.items():
        name = key.replace("-", "_")
        name = KEY_ALIASES.get(name, name)
        if name in NOT_SETTINGS:
            raise ConfigFileError(f"--config {path}: key {key!r} is not a training setting ({NOT_SETTINGS[name]})")
        if name not in fields:
            known = sorted({KEY_ALIASES.get(k, k) for k in fields} - {"model_options"} | {"option"})
            raise ConfigFileError(f"--config {path}: unknown key {key!r}; expected one of {', '.join(known)}")
        if name in out:
            raise ConfigFileError(f"--config {path}: key {key!r} sets {name}, which an earlier key already set")
        annotation = fields[name][0]
        if not _type_ok(annotation, value):
            raise ConfigFileError(f"--config {path}: key {key!r} must be {annotation.replace(' | None', '')}, "
                                  f"not {value!r}")
        out[name] = value
    return out
