"""`trajmodel`: train, evaluate and compare the trajectory predictors on the published warehouse splits."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from enum import Enum
from importlib.metadata import version as package_version
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from trajmodel.options import (Amp, Device, Model, Protocol, Recipe, SampleSet, Scheduler, Split,
                               module_constant, read_config_file, train_defaults)

app = typer.Typer(help="Trajectory predictors on the NGSIM warehouse: train, evaluate, compare, attention.",
                  no_args_is_help=True, add_completion=True)
console = Console(width=None if sys.stdout.isatty() else 160)
DEFAULT_WAREHOUSE = Path("warehouse")


def _value(choice):
    """The plain value of an option's enum member (what the library functions take)."""
    return choice.value if isinstance(choice, Enum) else choice


def _version(value: bool) -> None:
    if value:
        typer.echo(f"trajmodel {package_version('ngsim-warehouse')}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the installed version and exit.")) -> None:
    """Trajectory predictors on the NGSIM warehouse: train, evaluate, compare, attention."""


def _fail(err: Exception) -> None:
    console.print(f"[red]error:[/red] {err}", soft_wrap=True, highlight=False)
    raise typer.Exit(1)


def _handled():
    from schemas.warehouse import WarehouseError
    from trajmodel.models import UnknownModel
    from trajmodel.train import CheckpointMismatch, TrainingDiverged, TrainingFailed

    return (WarehouseError, UnknownModel, CheckpointMismatch, TrainingDiverged, TrainingFailed, FileNotFoundError, ValueError)


@app.command()
def models() -> None:
    """List the models with their parameter counts (STA-LSTM protocol, 5 output steps)."""
    from trajmodel.models import MODELS, build_model, count_parameters

    t = Table("model", "parameters", "description")
    for name, (_, desc) in MODELS.items():
        t.add_row(name, f"{count_parameters(build_model(name)):,}", desc)
    console.print(t)


TRAIN_DEFAULTS = train_defaults()  # TrainConfig's own defaults, read from its source: shown in --help, never passed


def _default(name: str) -> str:
    value = TRAIN_DEFAULTS.get(name)
    return f" Default: {'none' if value is None else value}."


def _given(ctx: typer.Context, name: str) -> bool:
    source = ctx.get_parameter_source(name)
    return source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")


@app.command()
def train(
    ctx: typer.Context,
    config: Optional[Path] = typer.Option(None, help="TOML file of settings (keys = these option names); options "
                                                     "given here override it. The resolved config is saved in the run."),
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    model: Optional[Model] = typer.Option(None, help="Model (see `trajmodel models`); required, here or in --config."),
    protocol: Optional[Protocol] = typer.Option(None, help="sta: 5 steps of 0.2 s (1 s); cs: 25 steps (5 s)." + _default("protocol")),
    epochs: Optional[int] = typer.Option(None, help="Epochs (default: the model's reference number)."),
    batch_size: Optional[int] = typer.Option(None, help="Samples per batch (reference 128)." + _default("batch_size")),
    lr: Optional[float] = typer.Option(None, help="Adam learning rate (reference 1e-3)." + _default("lr")),
    lr_decay: Optional[float] = typer.Option(None, help="Learning rate multiplied by this each epoch (1 = constant, reference)." + _default("lr_decay")),
    device: Optional[Device] = typer.Option(None, help="Where to train." + _default("device")),
    seed: Optional[int] = typer.Option(None, help="Seed; on CPU a run is reproducible for a seed and the same thread count (--threads)." + _default("seed")),
    max_samples: Optional[int] = typer.Option(None, help="Cap on training samples per epoch (quick runs)."),
    max_val_samples: Optional[int] = typer.Option(None, help="Cap on validation samples (default: --max-samples)."),
    option: list[str] = typer.Option([], "--option", "-o", help="Model option key=value (JSON value), e.g. -o grid='\"conv\"'."),
    run_id: Optional[str] = typer.Option(None, help="Run id (default: new); with --resume, the run to continue."),
    resume: bool = typer.Option(False, help="Continue run --run-id after its last checkpoint."),
    nproc: int = typer.Option(1, help="Data-parallel processes (spawns torchrun; gloo on CPU, nccl on CUDA)."),
    progress: bool = typer.Option(True, help="Show the progress bar."),
    patience: Optional[int] = typer.Option(None, help="Validations without a new best validation loss before stopping." + _default("patience")),
    val_every: Optional[int] = typer.Option(None, help="Training samples between validations (0: once per epoch)." + _default("val_every")),
    budget_s: Optional[float] = typer.Option(None, help="Wall seconds for the training loop (default: no limit)."),
    scheduler: Optional[Scheduler] = typer.Option(None, help="exponential uses --lr-decay; plateau: ReduceLROnPlateau." + _default("scheduler")),
    threads: Optional[int] = typer.Option(None, help="CPU threads (default: TRAJMODEL_THREADS or the free cores: usable cores less the load average)."),
    amp: Optional[Amp] = typer.Option(None, help="bf16 autocast: auto (CUDA only) | on | off." + _default("amp")),
    compile_model: Optional[bool] = typer.Option(None, "--compile/--no-compile", help="torch.compile the loss (CUDA)." + _default("compile")),
    log_every: Optional[int] = typer.Option(None, help="Optimiser steps per train row of metrics.csv." + _default("log_every")),
) -> None:
    """Train a model on the train split: validation each epoch (or --val-every samples), early stopping after
    --patience validations without improvement, best.pt beside last.pt, metrics.csv and TensorBoard in the run.
    Settings: TrainConfig's defaults, then the --config file, then the options given here."""
    from trajmodel.runs import new_run_id
    from trajmodel.train import TrainConfig, train as run_train

    opts = {}
    for o in option:
        k, _, v = o.partition("=")
        try:
            opts[k] = json.loads(v)
        except json.JSONDecodeError:
            opts[k] = v
    given = {"warehouse": str(warehouse), "model": model, "protocol": protocol, "epochs": epochs,
             "batch_size": batch_size, "lr": lr, "lr_decay": lr_decay, "device": device, "seed": seed,
             "max_samples": max_samples, "max_val_samples": max_val_samples, "run_id": run_id,
             "patience": patience, "val_every": val_every, "budget_s": budget_s, "scheduler": scheduler,
             "threads": threads, "amp": amp, "compile": compile_model, "log_every": log_every}
    param = {"compile": "compile_model"}
    try:
        settings = read_config_file(config) if config is not None else {}
        settings.setdefault("warehouse", str(warehouse))
        for key, value in given.items():
            if _given(ctx, param.get(key, key)):
                settings[key] = _value(value)
        if option:
            settings["model_options"] = {**settings.get("model_options", {}), **opts}
        if "model" not in settings:
            raise ValueError("--model is required (on the command line or as `model` in the --config file)")
        if nproc < 1:
            raise ValueError(f"--nproc must be an integer >= 1, not {nproc}")
        cfg = TrainConfig(**settings)
    except ValueError as err:
        _fail(err)
    if nproc > 1:
        rid = run_id or new_run_id(cfg.model)
        args = [a for a in sys.argv[1:] if not a.startswith("--nproc")]
        if "--nproc" in sys.argv:
            i = sys.argv.index("--nproc")
            args = sys.argv[1:i] + sys.argv[i + 2:]
        if not run_id:
            args += ["--run-id", rid]
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "trajmodel.cli", *args]
        console.print("running: " + " ".join(cmd))
        raise typer.Exit(subprocess.call(cmd, env={**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}))
    try:
        rid = run_train(cfg, resume=resume, progress=progress)
    except _handled() as err:
        _fail(err)
    if int(os.environ.get("RANK", 0)) == 0:
        console.print(f"run [bold]{rid}[/bold] done: {Path(cfg.warehouse) / 'models' / rid}")


def _print_result(res: dict) -> None:
    t = Table(title=f"{res['model']} ({res['run_id']}) on {res['split']}: data_version {res['data_version']} ({res['data_source']})")
    for c in ("step", "horizon (s)", "RMSE (m)", "RMSE (ft)", "NLL", "samples"):
        t.add_column(c, justify="right")
    for i, h in enumerate(res["horizon_s"]):
        nll = "" if res["nll"] is None else f"{res['nll'][i]:.3f}"
        t.add_row(str(i + 1), f"{h:.1f}", f"{res['rmse_m'][i]:.4f}", f"{res['rmse_ft'][i]:.4f}", nll, str(res["count"][i]))
    console.print(t)


@app.command()
def evaluate(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    run: str = typer.Option(..., help="Run id (see `trajmodel runs`)."),
    split: Split = typer.Option(Split.test, help="Split to score."),
    max_samples: Optional[int] = typer.Option(None, help="Score an evenly spaced subset of this many samples."),
    device: Device = typer.Option(Device.auto, help="Where to run the model."),
) -> None:
    """RMSE per step (m), NLL where probabilistic, counts; CSV/Markdown/PNG in reports/, rows in eval.results."""
    from trajmodel.evaluate import evaluate_run

    try:
        res = evaluate_run(warehouse, run, split.value, max_samples=max_samples, device=device.value)
    except _handled() as err:
        _fail(err)
    if res["checkpoint"] != "best.pt":
        console.print(f"note: run {run} predates best.pt; scored its {res['checkpoint']} (the weights after its last epoch)")
    _print_result(res)
    console.print(f"written: {res['reports']['csv']}, {res['reports']['md']}, {res['reports']['png']}")


def _print_compare(rows: list[dict], protocol: str) -> None:
    from trajmodel.compare import header

    t = Table(title=f"RMSE per horizon ({'0.2 s steps' if protocol == 'sta' else '1 s horizons'}; m unless unit says ft)")
    for c in ("model", "source", "data", "unit", *header(protocol)):
        t.add_column(c, justify="right" if c.endswith(" s") else "left")
    for r in rows:
        t.add_row(r["model"], r["source"], r["data"], r["unit"], *["" if v is None else f"{v:.4f}" for v in r["values"]])
    console.print(t)
    if protocol == "sta":
        console.print("rows in ft: physics-notebook protocol (0.1 ... 0.5 s, feet, raw 10 Hz tracks; spec 4.6)")


@app.command()
def compare(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    protocol: Protocol = typer.Option(Protocol.sta, help="sta: 0.2 ... 1.0 s columns; cs: 1 ... 5 s columns."),
    split: Split = typer.Option(Split.test, help="Split the runs were evaluated on."),
) -> None:
    """Every evaluated run beside the published numbers; CSV/Markdown/PNG in reports/."""
    from trajmodel.compare import compare as run_compare

    try:
        rows, files = run_compare(warehouse, protocol.value, split.value)
    except _handled() as err:
        _fail(err)
    _print_compare(rows, protocol.value)
    console.print(f"written: {files['csv']}, {files['md']}, {files['png']}")


@app.command()
def attention(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    run: str = typer.Option(..., help="Run id of a model with attention (sta-lstm, hybrid, sa-lstm)."),
    split: Split = typer.Option(Split.test, help="Split to export."),
    max_samples: Optional[int] = typer.Option(20000, help="Samples to export (evenly spaced)."),
    device: Device = typer.Option(Device.auto, help="Where to run the model."),
) -> None:
    """Export attention weights and draw the temporal (last 6 steps) and 3x13 spatial figures."""
    from trajmodel.attention import NoAttention, export

    try:
        res = export(warehouse, run, split.value, max_samples, device.value)
    except (NoAttention, *_handled()) as err:
        _fail(err)
    console.print(f"{res['samples']} samples; written: " + ", ".join(res["files"].values()))


@app.command()
def report(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    device: Device = typer.Option(Device.auto, help="Where to run the models for the gallery's predictions and attention."),
) -> None:
    """One self-contained HTML page of the results (no network, images inline): WAREHOUSE/reports/index.html."""
    from trajmodel.report import build_report

    try:
        path = build_report(warehouse, device.value)
    except _handled() as err:
        _fail(err)
    console.print(f"written: {path}")


@app.command()
def runs(warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder.")) -> None:
    """List the training runs of eval.runs."""
    from trajmodel.runs import all_runs

    t = Table("run_id", "model", "protocol", "status", "stopped by", "epochs", "params", "data_version")
    rows = all_runs(warehouse)
    for r in rows:
        t.add_row(r["run_id"], r["model"], r["protocol"], r["status"], str(r.get("stop_reason") or ""),
                  f"{r['epochs_done']}/{r['epochs']}", f"{r['n_params']:,}", str(r["data_version"]))
    console.print(t)
    sources = {str(r["data_version"]): str(r["data_source"]) for r in rows}
    for version, source in sources.items():  # where each data version came from (the manifest's provenance)
        console.print(f"data_version {version}: {source}", soft_wrap=True, highlight=False)


def _bench_config(warehouse, models, seeds, seed, protocol, budget, recipe, sample_set, test_every, n_boot, device):
    from trajmodel.benchmark import ORDER, BenchmarkConfig

    return BenchmarkConfig(warehouse=str(warehouse), models=[m for m in models.split(",") if m] or list(ORDER),
                           seeds=seeds, seed=seed, protocol=_value(protocol), budget_min=budget or None,
                           recipe=_value(recipe), sample_set=_value(sample_set), test_every=test_every, n_boot=n_boot,
                           device=_value(device))


def _print_table(title: str, head: list[str], rows: list[list[str]]) -> None:
    t = Table(title=title, title_justify="left")
    for i, c in enumerate(head):
        t.add_column(c, justify="left" if i == 0 else "right", overflow="fold")
    for r in rows:
        t.add_row(*r)
    console.print(t)


DEFAULT_BUDGET_MIN = module_constant("benchmark.py", "DEFAULT_BUDGET_MIN")  # read, not imported: the CLI starts fast
DEFAULT_SEEDS = module_constant("benchmark.py", "DEFAULT_SEEDS")
BUDGET_HELP = ("Minutes of training in total, split equally over the learned models' runs (models x seeds); "
               "0: no limit (early stopping or the recipe's maximum epochs end each run).")


@app.command()
def benchmark(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    models: str = typer.Option("", help="Comma-separated models (default: cv and every learned model)."),
    seeds: int = typer.Option(DEFAULT_SEEDS, help="Training runs (seeds) per model."),
    seed: int = typer.Option(0, help="First seed; runs use seed, seed + 1, ..."),
    protocol: Protocol = typer.Option(Protocol.sta, help="sta: 5 steps to 1 s (STA-LSTM protocol); cs: 25 steps to 5 s (CS-LSTM)."),
    budget: float = typer.Option(DEFAULT_BUDGET_MIN, help=BUDGET_HELP),
    recipe: Recipe = typer.Option(Recipe.quick, help="quick (lr 1e-2, plateau decay, 5k-sample epochs) | reference (spec 6)."),
    sample_set: SampleSet = typer.Option(SampleSet.all, help="all: the whole test split; sta-eval: without the batches of 128 that "
                                                            "have no neighbour (the STA-LSTM evaluation's set)."),
    test_every: int = typer.Option(1, help="Score every N-th sample of the set (1: all)."),
    n_boot: int = typer.Option(1000, help="Bootstrap replicates."),
    device: Device = typer.Option(Device.auto, help="Where to train and score."),
    progress: bool = typer.Option(True, help="Show progress bars."),
) -> None:
    """Every model x seeds, trained until validation stops improving or the budget ends, scored on the test
    split: RMSE with 95 % cluster-bootstrap intervals, ADE/FDE, NLL, maneuvers, paired differences to sta-lstm."""
    from trajmodel.benchmark import describe, diff_table, main_table, maneuver_table, run_benchmark

    try:
        cfg = _bench_config(warehouse, models, seeds, seed, protocol, budget, recipe, sample_set, test_every, n_boot, device)
        res = run_benchmark(cfg, progress=progress, log=console.print)
    except _handled() as err:
        _fail(err)
    console.print(describe(res))
    _print_table("RMSE (m) per horizon, mean over seeds [95 % CI]; ADE/FDE (m)", *main_table(res))
    if res["baseline"]:
        _print_table(f"paired differences to {res['baseline']} (m) [95 % CI]", *diff_table(res))
    _print_table(f"RMSE (m) at {res['horizon_s'][-1]:g} s by maneuver [95 % CI]", *maneuver_table(res))
    console.print("written: " + ", ".join(res["files"].values()))


@app.command()
def ablate(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    seeds: int = typer.Option(1, help="Training runs (seeds) per variant and for sta-lstm."),
    seed: int = typer.Option(0, help="First seed."),
    protocol: Protocol = typer.Option(Protocol.sta, help="Prediction protocol (as for benchmark)."),
    budget: float = typer.Option(10.0, help="Minutes of training in total, split equally over all runs; 0: no limit."),
    recipe: Recipe = typer.Option(Recipe.quick, help="Training recipe (as for benchmark)."),
    sample_set: SampleSet = typer.Option(SampleSet.all, help="Test set of the final comparison (as for benchmark)."),
    test_every: int = typer.Option(1, help="Score every N-th test sample (1: all)."),
    n_boot: int = typer.Option(1000, help="Bootstrap replicates."),
    device: Device = typer.Option(Device.auto, help="Where to train and score."),
    progress: bool = typer.Option(True, help="Show progress bars."),
) -> None:
    """Hybrid ablation (pool, grid, positional encoding, dropout, layers), selected on validation loss only,
    then the selected variant against sta-lstm on test."""
    from trajmodel.ablation import conclusion, run_ablation

    try:
        cfg = _bench_config(warehouse, "hybrid", seeds, seed, protocol, budget, recipe, sample_set, test_every, n_boot, device)
        res = run_ablation(cfg, progress=progress, log=console.print)
    except _handled() as err:
        _fail(err)
    rows = [[r["variant"], f"{r['val_loss']:.4f}", "n/a" if r["val_loss_sd"] is None else f"{r['val_loss_sd']:.4f}",
             r["runs"][0]["stop_reason"] or "",
             "selected" if r["selected"] else ""] for r in res["variants"]]
    _print_table("hybrid variants: best validation loss (ft^2), mean over seeds", ["variant", "val loss", "SD", "stopped by", ""], rows)
    console.print(conclusion(res))
    console.print("written: " + ", ".join(res["files"].values()))


@app.command("train-all")
def train_all(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    budget: float = typer.Option(DEFAULT_BUDGET_MIN, help="Minutes of training in total, split equally over the learned "
                                 "models (as for benchmark); 0: no limit."),
    recipe: Recipe = typer.Option(Recipe.quick, help="Training recipe (the benchmark's)."),
    epochs: Optional[int] = typer.Option(None, help="Maximum epochs per learned model (default: the recipe's)."),
    max_samples: Optional[int] = typer.Option(None, help="Training samples per epoch (default: the recipe's)."),
    eval_samples: Optional[int] = typer.Option(None, help="Test samples scored per model, evenly spaced (default: all)."),
    models: str = typer.Option("", help="Comma-separated subset (default: hybrid, sta-lstm and every baseline)."),
    lr: Optional[float] = typer.Option(None, help="Adam learning rate (default: the recipe's)."),
    device: Device = typer.Option(Device.auto, help="Where to train and score."),
    seed: int = typer.Option(0, help="Seed."),
    progress: bool = typer.Option(True, help="Show progress bars."),
) -> None:
    """Train hybrid, sta-lstm and the baselines once with the benchmark's recipe, evaluate each on test, print
    `compare` (one seed: `trajmodel benchmark` gives the intervals)."""
    from trajmodel.compare import compare as run_compare
    from trajmodel.trainall import train_all as run_all

    try:
        results = run_all(warehouse, budget_min=budget, recipe=_value(recipe), epochs=epochs, max_samples=max_samples,
                          eval_samples=eval_samples, models=[m for m in models.split(",") if m] or None, lr=lr,
                          device=device.value, seed=seed, progress=progress, log=console.print)
        rows, files = run_compare(warehouse, "sta", "test")
    except _handled() as err:
        _fail(err)
    _print_compare(rows, "sta")
    console.print(f"written: {files['md']}, {files['png']}")
    cv = next((r for r in results if r["model"] == "cv"), None)
    if cv is not None:
        worse = [r["model"] for r in results if r["model"] not in ("cv", "physics-notebook") and r["rmse_m"][-1] >= cv["rmse_m"][-1]]
        if worse:
            console.print(f"[yellow]not better than cv at {cv['horizon_s'][-1]:g} s: {', '.join(worse)}[/yellow]")
        else:
            console.print(f"every learned model beats cv at {cv['horizon_s'][-1]:g} s ({cv['rmse_m'][-1]:.4f} m)")


if __name__ == "__main__":
    app()
