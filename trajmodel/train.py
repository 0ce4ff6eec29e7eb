"""Training: the reference recipe (Adam, lr 1e-3, batch 128, masked MSE in ft^2, gradient-norm clip 10; spec 6)
with a protocol that stops when validation stops improving, resumable, data-parallel under torchrun.

Configuration (:class:`TrainConfig`; every field is checked when the config is built, a bad value raises
ValueError naming the field and its CLI option):

- ``epochs``: the maximum number of epochs (None: the model's reference number, 10; cs-lstm-m 8; hybrid 50).
- ``val_every``: training samples between validations (0: once per epoch, after its last batch). Validation
  uses ``max_val_samples`` evenly spaced validation samples (default ``max_samples``; None: the whole split).
- ``patience``: validations in a row without a new best validation loss before training stops
  (stop_reason 'early_stop'). Only losses of one objective are compared: cs-lstm-m changes from MSE
  pre-training to NLL + BCE, and its best is reset then. Patience exhausted in an earlier objective ends that
  phase, not the run: cs-lstm-m goes on to NLL + BCE at once (the rest of its epochs and budget; ``final_phase``
  in last.pt), with its own best and patience; each validation's objective is in history.json.
- ``budget_s``: wall seconds for the training loop (steps and validations; None: no limit). When it is spent the
  run validates once more and stops (stop_reason 'budget'). A resumed run counts the seconds it already used.
- ``scheduler``: "none" (constant lr, the reference), "exponential" (lr of epoch e = lr * lr_decay**e; chosen
  automatically when ``lr_decay`` != 1), "plateau" (torch ReduceLROnPlateau on the validation loss: lr times
  ``plateau_factor`` after ``plateau_patience`` validations without improvement).
- ``threads``: CPU threads of torch (None: ``TRAJMODEL_THREADS`` if set, else the free cores, see
  :func:`cpu_threads`); printed at the start of every run and recorded as ``threads_used`` in config.json and
  the run row's config, and in its ``device`` ("cpu, 2 CPU thread(s)"). On CPU a seed reproduces a run exactly
  for the same thread count (and torch build); another thread count can change the last bits of the sums.
- ``amp``: bf16 autocast of forward and loss ("auto": on CUDA only; "on"/"off"). ``compile``: torch.compile the
  loss module (CUDA; off by default: the neighbour count changes every batch, so it compiles with dynamic shapes).
- ``log_every``: optimiser steps per train row of metrics.csv (the row's loss is the mean over those steps).

Large batches (CUDA): the loss is a per-sample mean, so the gradient scale does not grow with the batch. The
learning rate is used as given; with a batch of B samples we use lr = 1e-3 * sqrt(B / 128) (square-root
scaling for Adam), e.g. 8e-3 at B = 8,192. Nothing rescales it silently.

CPU speed: ``pick_device`` enables ``torch.set_flush_denormal(True)``. Saturated LSTM gates give denormal
floats, which the CPU computes about 3.6x slower (cs-lstm at lr 1e-2, issue 9); flushing them to zero leaves the
loss unchanged to the printed digits (bench/train_speed.py checks both paths on the same batches). CUDA: the
split's tensors are moved to the device once (:meth:`trajmodel.data.SplitData.to`), batches are gathered there.

A run lives in ``warehouse/models/<run id>/``:

- ``config.json``: the full :class:`TrainConfig` and the warehouse data_version.
- ``last.pt``: the state after the last validation or epoch end (weights, optimiser, scheduler, rng, position
  in the epoch, best so far, history); ``--resume`` continues from it.
- ``best.pt``: the weights of the best validation loss (what evaluation uses), with its step and loss.
  Both load with ``torch.load(path, weights_only=True)``: plain tensors, numbers, strings, lists and dicts.
- ``metrics.csv``: ``step,samples,epoch,phase,loss,lr,wall_s``; phase 'train' (mean training loss of the last
  ``log_every`` steps) or 'val' (validation loss); losses in ft^2 (MSE) or NLL units; wall_s since the run began.
- ``tb/``: the same scalars as TensorBoard events (``tensorboard --logdir warehouse/models``).
- ``history.json``: one entry per validation (step, samples, epoch, train_loss, val_loss, lr, wall_s).

Its row in ``eval.runs``: status 'running' while it trains, 'finished' when it stopped for one of the reasons
below, 'failed' when an error ended it (the error is re-raised as :class:`TrainingFailed` or
:class:`TrainingDiverged`); ``stop_reason`` 'early_stop' | 'budget' | 'max_epochs' | 'failed'; ``best_val_loss``,
``best_step`` (optimiser steps); ``final_val_loss`` is the last validation. Untrained models (cv,
physics-notebook) are 'finished' with stop_reason 'max_epochs' after 0 epochs; cv gets one validation (a
single 'val' row at step 0 in metrics.csv, lr 0), physics-notebook none (it is scored on raw tracks).

Data-parallel: under ``torchrun`` (env WORLD_SIZE > 1) every rank takes every WORLD_SIZE-th sample of the same
seeded permutation, gradients are averaged by DistributedDataParallel (gloo on CPU, nccl on CUDA), rank 0 writes;
stop decisions (early stop, budget) are taken on rank 0 and broadcast.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import torch
import torch.distributed as dist
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.tensorboard import SummaryWriter

from trajmodel.data import PROTOCOL_FUT_FRAMES, SplitData, fut_len, open_split
from trajmodel.models import MODELS, UnknownModel, build_model, count_parameters
from trajmodel.runs import data_source, new_run_id, run_dir, upsert_run, utc_now

console = Console(stderr=True)

SCHEDULERS = ("none", "exponential", "plateau")
RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
METRICS_COLUMNS = ["step", "samples", "epoch", "phase", "loss", "lr", "wall_s"]
VAL_BATCH = 512


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite."""


class TrainingFailed(RuntimeError):
    """An error ended a run; the run is marked 'failed' in eval.runs."""


class CheckpointMismatch(ValueError):
    """A checkpoint that belongs to another model (or is not a trajmodel checkpoint)."""


def _check_int(name: str, option: str, value, minimum: int, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        none = " (or unset)" if allow_none else ""
        raise ValueError(f"{name} ({option}) must be an integer >= {minimum}{none}, not {value!r}")


def _check_float(name: str, option: str, value, low: float, high: float = math.inf, *, low_open: bool = True,
                 allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bound = f"> {low:g}" if low_open else f">= {low:g}"
        upper = "" if high == math.inf else f" and <= {high:g}"
        none = " (or unset)" if allow_none else ""
        raise ValueError(f"{name} ({option}) must be a finite number {bound}{upper}{none}, not {value!r}")


def _choice(name: str, option: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name} ({option}) must be one of {', '.join(map(str, choices))}, not {value!r}")


@dataclass
class TrainConfig:
    warehouse: str
    model: str
    protocol: str = "sta"  # sta: 5 steps of 0.2 s (1 s); cs: 25 steps (5 s)
    epochs: int | None = None  # maximum epochs; None: the model's reference default (10; cs-lstm-m 8; hybrid 50)
    batch_size: int = 128
    lr: float = 1e-3
    lr_decay: float = 1.0  # exponential scheduler: lr of epoch e = lr * lr_decay**e (1.0: constant, the reference)
    clip: float = 10.0
    device: str = "auto"
    seed: int = 0
    max_samples: int | None = None  # per-epoch cap on training samples
    max_val_samples: int | None = None  # cap on validation samples (default: max_samples)
    model_options: dict = field(default_factory=dict)
    run_id: str | None = None
    patience: int = 5  # validations without improvement before stopping
    val_every: int = 0  # training samples between validations; 0 = once per epoch
    budget_s: float | None = None  # wall seconds for the training loop; None = no limit
    scheduler: str = "none"  # none | exponential | plateau
    plateau_factor: float = 0.5
    plateau_patience: int = 1
    threads: int | None = None  # CPU threads; None: TRAJMODEL_THREADS or the usable cores
    amp: str = "auto"  # bf16 autocast: auto (CUDA only) | on | off
    compile: bool = False  # torch.compile the loss module
    log_every: int = 10  # optimiser steps per train row of metrics.csv

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming the first bad field and its CLI option."""
        if self.model not in MODELS:
            raise UnknownModel(f"unknown model {self.model!r}; choose one of: {', '.join(MODELS)}")
        _choice("protocol", "--protocol", self.protocol, sorted(PROTOCOL_FUT_FRAMES))
        _check_int("epochs", "--epochs", self.epochs, 1, allow_none=True)
        _check_int("batch_size", "--batch-size", self.batch_size, 1)
        _check_float("lr", "--lr", self.lr, 0.0)
        _check_float("lr_decay", "--lr-decay", self.lr_decay, 0.0, 1.0)
        _check_float("clip", "--clip", self.clip, 0.0)
        _choice("device", "--device", self.device, ("auto", "cpu", "cuda"))
        _check_int("seed", "--seed", self.seed, 0)
        _check_int("max_samples", "--max-samples", self.max_samples, 1, allow_none=True)
        _check_int("max_val_samples", "--max-val-samples", self.max_val_samples, 1, allow_none=True)
        if not isinstance(self.model_options, dict):
            raise ValueError(f"model_options (--option) must be a dict of key=value, not {self.model_options!r}")
        _check_int("patience", "--patience", self.patience, 1)
        _check_int("val_every", "--val-every", self.val_every, 0)
        _check_float("budget_s", "--budget-s", self.budget_s, 0.0, allow_none=True)
        _choice("scheduler", "--scheduler", self.scheduler, SCHEDULERS)
        _check_float("plateau_factor", "--plateau-factor", self.plateau_factor, 0.0, 1.0)
        _check_int("plateau_patience", "--plateau-patience", self.plateau_patience, 0)
        _check_int("threads", "--threads", self.threads, 1, allow_none=True)
        _choice("amp", "--amp", self.amp, ("auto", "on", "off"))
        if not isinstance(self.compile, bool):
            raise ValueError(f"compile (--compile) must be true or false, not {self.compile!r}")
        _check_int("log_every", "--log-every", self.log_every, 1)
        if self.run_id is not None and not (isinstance(self.run_id, str) and RUN_ID.fullmatch(self.run_id)):
            raise ValueError(f"run_id (--run-id) must be 1-128 letters, digits, '.', '_' or '-' starting with a letter "
                             f"or digit (it names a folder under models/), not {self.run_id!r}")
        if self.scheduler == "none" and self.lr_decay != 1.0:
            self.scheduler = "exponential"

    def resolved_epochs(self) -> int:
        if self.epochs is not None:
            return self.epochs
        return MODELS[self.model][0].default_epochs


def cpu_threads(threads: int | None = None, world: int = 1) -> int:
    """Threads for torch on CPU: ``threads``, else env TRAJMODEL_THREADS, else the free cores: the cores this
    process may run on (``os.sched_getaffinity``) less the 1-minute load average, at least 1, shared by the
    data-parallel processes. On a busy machine more OpenMP threads than free cores are much slower than one
    (1,052 vs 34 samples/s for sta-lstm with two threads on a loaded 2-core machine, measured earlier)."""
    if threads is None and os.environ.get("TRAJMODEL_THREADS"):
        env = os.environ["TRAJMODEL_THREADS"]
        if not env.isdigit() or int(env) < 1:
            raise ValueError(f"TRAJMODEL_THREADS must be an integer >= 1, not {env!r}")
        threads = int(env)
    if threads:
        return threads
    usable = len(os.sched_getaffinity(0))
    free = min(usable, math.floor(usable - os.getloadavg()[0] + 0.5))
    return max(1, free // world)


def pick_device(device: str, threads: int | None = None, world: int = 1) -> torch.device:
    """The torch device for ``auto | cpu | cuda``; sets torch's CPU threads (see :func:`cpu_threads`) and
    flushes denormal floats to zero (CPU speed, see the module docstring)."""
    n = cpu_threads(threads, world)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    torch.set_flush_denormal(True)
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here; use --device cpu or auto")
    if device not in ("cpu", "cuda"):
        raise ValueError(f"--device must be auto, cpu or cuda, not {device!r}")
    return torch.device(device)


def _dist() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


class _LossModule(torch.nn.Module):
    """Wraps a model so that DistributedDataParallel and torch.compile see the training loss as its forward."""

    def __init__(self, model) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch, epoch: int, total: int) -> torch.Tensor:
        return self.model.loss(batch, epoch, total)


def load_checkpoint(path: Path, model_name: str | None = None) -> dict:
    """A checkpoint (best.pt, last.pt or a legacy checkpoint.pt), loaded with ``weights_only=True`` (datetime
    allowed: checkpoint.pt stored its created_utc as one); checks it belongs to ``model_name``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: the run has no checkpoint yet")
    try:
        with torch.serialization.safe_globals([datetime]):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError... for foreign files
        raise CheckpointMismatch(f"{path} is not a trajmodel checkpoint loadable with weights_only=True ({err})") from err
    if not isinstance(ckpt, dict) or "model" not in ckpt or "state_dict" not in ckpt:
        raise CheckpointMismatch(f"{path} is not a trajmodel checkpoint (no 'model'/'state_dict' entries)")
    if model_name is not None and ckpt["model"] != model_name:
        raise CheckpointMismatch(
            f"{path} is a checkpoint of model {ckpt['model']!r}, not {model_name!r}; "
            f"resume it with --model {ckpt['model']} or start a new run"
        )
    return ckpt


LEGACY_CHECKPOINT = "checkpoint.pt"  # runs trained before best.pt/last.pt (d9f5d84): weights after the last epoch


def load_weights(folder: Path, model_name: str) -> tuple[dict, str]:
    """(checkpoint, its file name) of the weights a run is scored with: ``best.pt`` (the best validation loss);
    for a run made before best.pt existed, its ``checkpoint.pt`` (the weights after its last epoch)."""
    folder = Path(folder)
    if not (folder / "best.pt").exists() and (folder / LEGACY_CHECKPOINT).exists():
        return load_checkpoint(folder / LEGACY_CHECKPOINT, model_name), LEGACY_CHECKPOINT
    if not (folder / "best.pt").exists():
        raise FileNotFoundError(f"{folder} has no best.pt (nor an older run's {LEGACY_CHECKPOINT}): the run has not "
                                f"validated yet; resume it with `trajmodel train --resume --run-id {folder.name}` or train it again")
    return load_checkpoint(folder / "best.pt", model_name), "best.pt"


def _save(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


@torch.no_grad()
def validation_loss(model, data: SplitData, cfg: TrainConfig, epoch: int, total: int, device) -> float:
    """Mean training loss over ``max_val_samples`` (default ``max_samples``) evenly spaced samples of ``data``."""
    model.eval()
    tot, n = 0.0, 0
    cap = cfg.max_val_samples or cfg.max_samples
    for batch in data.batches(VAL_BATCH, cfg.protocol, max_samples=cap):
        with _autocast(cfg, device):
            loss = model.loss(batch.to(device), epoch, total)
        tot += float(loss.detach()) * batch.size
        n += batch.size
    model.train()
    return tot / max(n, 1)


def _autocast(cfg: TrainConfig, device: torch.device):
    on = cfg.amp == "on" or (cfg.amp == "auto" and device.type == "cuda")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=on)


def _make_scheduler(cfg: TrainConfig, opt):
    if cfg.scheduler == "exponential":
        return torch.optim.lr_scheduler.ExponentialLR(opt, gamma=cfg.lr_decay)
    if cfg.scheduler == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.plateau_factor,
                                                          patience=cfg.plateau_patience)
    return None


class _Metrics:
    """metrics.csv and TensorBoard events of a run (rank 0 only); on resume, rows after the checkpoint's step
    (written after it, before an interruption) are dropped."""

    def __init__(self, out: Path, resume_step: int | None) -> None:
        path = out / "metrics.csv"
        kept = []
        if resume_step is not None and path.exists():
            with path.open(newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        self.file = path.open("w", newline="")
        self.csv = csv.DictWriter(self.file, METRICS_COLUMNS)
        self.csv.writeheader()
        self.csv.writerows(kept)
        self.file.flush()
        self.tb = SummaryWriter(str(out / "tb"), purge_step=resume_step + 1 if resume_step is not None else None)

    def row(self, step: int, samples: int, epoch: int, phase: str, loss: float, lr: float, wall_s: float) -> None:
        self.csv.writerow({"step": step, "samples": samples, "epoch": epoch, "phase": phase, "loss": f"{loss:.6g}",
                           "lr": f"{lr:.6g}", "wall_s": f"{wall_s:.3f}"})
        self.file.flush()
        self.tb.add_scalar(f"loss/{phase}", loss, step)
        if phase == "train":
            self.tb.add_scalar("lr", lr, step)

    def close(self) -> None:
        self.file.close()
        self.tb.close()


@dataclass
class _State:
    """Where training stands; saved in last.pt (plain numbers, strings, lists, dicts)."""

    epoch: int = 0  # epoch of the next batch (0-based); epochs done = epoch when batch == 0
    batch: int = 0  # next batch in that epoch
    step: int = 0  # optimiser steps done
    samples: int = 0  # training samples seen, all ranks
    next_val: int = 0  # samples at which the next validation is due (val_every > 0)
    train_seconds: float = 0.0  # wall seconds of the training loop in earlier sessions
    best_val_loss: float | None = None
    best_step: int | None = None
    best_objective: str | None = None
    bad_validations: int = 0
    final_phase: bool = False  # patience ended an earlier objective (cs-lstm-m pre-training): the last one from now on
    last_val_step: int = -1
    stop_reason: str | None = None
    history: list = field(default_factory=list)


def train(cfg: TrainConfig, *, resume: bool = False, progress: bool = True, stop_after_epoch: int | None = None) -> str:
    """Trains ``cfg.model`` on the warehouse's train split; returns the run id.

    ``resume=True`` continues run ``cfg.run_id`` from its last.pt. ``stop_after_epoch`` ends the process early
    after that many epochs in total (used to simulate an interruption; the run stays 'running').
    """
    cfg.validate()
    rank, world, local_rank = _dist()
    device = pick_device(cfg.device, cfg.threads, world)
    threads = torch.get_num_threads()  # recorded: on CPU a seed reproduces a run for the same thread count
    if world > 1:
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if device.type == "cuda":
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)

    wh_dir = Path(cfg.warehouse)
    train_data, manifest = open_split(wh_dir, "train")
    val_data, _ = open_split(wh_dir, "val")
    data_version = manifest.get("data_version")

    ckpt = None
    if resume:
        if not cfg.run_id:
            raise ValueError("--resume needs --run-id of the run to continue")
        ckpt = load_checkpoint(run_dir(wh_dir, cfg.run_id) / "last.pt", cfg.model)
        saved = ckpt["config"]
        # the run's own settings win, except the maximum epochs and budget (resume may extend a run) and the device
        for k in ("protocol", "batch_size", "lr", "lr_decay", "clip", "seed", "max_samples", "max_val_samples",
                  "model_options", "patience", "val_every", "scheduler", "plateau_factor", "plateau_patience", "log_every"):
            setattr(cfg, k, saved.get(k, getattr(cfg, k)))
        if cfg.epochs is None:
            cfg.epochs = saved["epochs"]
        cfg.validate()
    cfg.run_id = cfg.run_id or new_run_id(cfg.model)
    cfg.epochs = cfg.resolved_epochs()
    out = run_dir(wh_dir, cfg.run_id)

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.model, fut_len(cfg.protocol), **cfg.model_options).to(device)
    n_params = count_parameters(model)
    run_row = {
        "run_id": cfg.run_id, "model": cfg.model, "protocol": cfg.protocol, "data_version": data_version,
        "data_source": data_source(manifest), "status": "running", "epochs": cfg.epochs, "epochs_done": 0,
        "n_params": n_params, "config": json.dumps({**asdict(cfg), "threads_used": threads}), "created_utc": utc_now(),
        "device": f"{device}, {threads} CPU thread(s)",
    }
    if ckpt is not None:
        run_row["created_utc"] = datetime.fromisoformat(ckpt["created_utc"])
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps({**asdict(cfg), "threads_used": threads, "data_version": data_version}, indent=2))
        upsert_run(wh_dir, run_row)
        console.print(f"{cfg.model} run {cfg.run_id}: {device}, {threads} CPU thread(s), "
                      f"{n_params:,} parameters, up to {cfg.epochs} epoch(s)")
    try:
        state = _fit(cfg, model, train_data, val_data, device, out, run_row, ckpt, data_version,
                     rank=rank, world=world, progress=progress, stop_after_epoch=stop_after_epoch)
    except BaseException as err:
        if rank == 0:
            run_row.update(status="failed", stop_reason="failed", finished_utc=utc_now())
            upsert_run(wh_dir, run_row)
        if isinstance(err, (TrainingDiverged, KeyboardInterrupt, SystemExit)):
            raise
        raise TrainingFailed(f"{cfg.model} run {cfg.run_id} failed ({type(err).__name__}: {err}); it is marked "
                             f"'failed' in eval.runs; resume it from {out / 'last.pt'} with --resume --run-id {cfg.run_id}") from err
    if rank == 0:
        finished = state.stop_reason is not None
        run_row.update(
            status="finished" if finished else "running", stop_reason=state.stop_reason,
            epochs_done=state.epoch, finished_utc=utc_now() if finished else None, train_seconds=state.train_seconds,
            final_train_loss=state.history[-1]["train_loss"] if state.history else None,
            final_val_loss=state.history[-1]["val_loss"] if state.history else None,
            best_val_loss=state.best_val_loss, best_step=state.best_step,
        )
        upsert_run(wh_dir, run_row)
        if finished:
            best = "none" if state.best_val_loss is None else f"{state.best_val_loss:.4f} at step {state.best_step}"
            console.print(f"{cfg.model} stopped by {state.stop_reason} after {state.step} steps, {state.samples:,} samples, "
                          f"{state.train_seconds:.0f} s; best validation loss {best} (best.pt)")
    if world > 1:
        dist.barrier()
    return cfg.run_id


def _fit(cfg, model, train_data, val_data, device, out, run_row, ckpt, data_version, *, rank, world, progress,
         stop_after_epoch) -> _State:
    """The training loop; returns the final state (stop_reason None when ``stop_after_epoch`` interrupted it)."""
    trainable = count_parameters(model) > 0
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr) if trainable else None
    sched = _make_scheduler(cfg, opt) if trainable else None
    state = _State(next_val=cfg.val_every)
    if ckpt is not None:
        model.load_state_dict(ckpt["state_dict"])
        if opt is not None and ckpt.get("optim"):
            opt.load_state_dict(ckpt["optim"])
        if sched is not None and ckpt.get("sched"):
            sched.load_state_dict(ckpt["sched"])
        torch.set_rng_state(ckpt["rng"])
        state = _State(**ckpt["state"])
        state.stop_reason = None
    created = run_row["created_utc"].isoformat()
    t0 = time.perf_counter()

    def wall() -> float:
        """Wall seconds of the training loop, earlier sessions included."""
        return state.train_seconds + time.perf_counter() - t0

    def checkpoint(kind: str) -> None:
        if rank != 0:
            return
        base = {"format": 2, "model": cfg.model, "config": asdict(cfg), "data_version": data_version,
                "epoch": state.epoch, "step": state.step, "created_utc": created}
        if kind == "best":
            _save(out / "best.pt", {**base, "state_dict": model.state_dict(), "val_loss": state.best_val_loss})
            return
        _save(out / "last.pt", {
            **base, "state_dict": model.state_dict(), "optim": opt.state_dict() if opt else {},
            "sched": sched.state_dict() if sched else {}, "rng": torch.get_rng_state(),
            "state": {**asdict(state), "train_seconds": wall()},
        })
        (out / "history.json").write_text(json.dumps(state.history, indent=2))

    if not trainable:
        state.stop_reason = "max_epochs"
        if not getattr(model, "notebook_protocol", False):
            val = validation_loss(model, val_data, cfg, 0, 1, device)
            state.best_val_loss, state.best_step = val, 0
            state.history.append({"step": 0, "samples": 0, "epoch": 0, "train_loss": None, "val_loss": val,
                                  "lr": None, "wall_s": 0.0})
            if rank == 0:
                metrics = _Metrics(out, None)
                metrics.row(0, 0, 0, "val", val, 0.0, 0.0)
                metrics.close()
        checkpoint("best")
        checkpoint("last")
        return state

    metrics = _Metrics(out, state.step if ckpt is not None else None) if rank == 0 else None
    step_model = model
    if world > 1:
        step_model = DistributedDataParallel(_LossModule(model), device_ids=[device.index] if device.type == "cuda" else None,
                                             find_unused_parameters=True)
    elif cfg.compile:
        step_model = torch.compile(_LossModule(model), dynamic=True)
    data = train_data.to(device) if device.type == "cuda" else train_data
    final_objective = model.objective(cfg.epochs - 1, cfg.epochs)

    def phase_epoch(epoch: int) -> int:
        """The epoch the model's objective is taken at: the last one once patience ended an earlier objective."""
        return cfg.epochs - 1 if state.final_phase else epoch

    def lr_now() -> float:
        return float(opt.param_groups[0]["lr"])

    def agree(flag: bool) -> bool:
        """Rank 0's decision, on every rank."""
        if world == 1:
            return flag
        t = torch.tensor([float(flag)], device=device)
        dist.broadcast(t, 0)
        return bool(t.item())

    def validate(epoch: int, train_loss: float | None) -> bool:
        """Validation loss, best checkpoint, scheduler, patience; True when patience is exhausted."""
        val = validation_loss(model, val_data, cfg, phase_epoch(epoch), cfg.epochs, device)
        objective = model.objective(phase_epoch(epoch), cfg.epochs)
        state.last_val_step = state.step
        if state.best_objective != objective:  # a new objective: its losses are not comparable with the old ones
            state.best_val_loss, state.best_objective, state.bad_validations = None, objective, 0
        improved = state.best_val_loss is None or val < state.best_val_loss
        if improved:
            state.best_val_loss, state.best_step, state.bad_validations = val, state.step, 0
            checkpoint("best")
        else:
            state.bad_validations += 1
        if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
            sched.step(val)
        state.history.append({"step": state.step, "samples": state.samples, "epoch": epoch + 1, "train_loss": train_loss,
                              "val_loss": val, "lr": lr_now(), "wall_s": wall(), "objective": objective})
        if metrics:
            metrics.row(state.step, state.samples, epoch + 1, "val", val, lr_now(), wall())
            console.print(f"{cfg.model} epoch {epoch + 1} step {state.step}: val {val:.4f}"
                          f"{' (best)' if improved else f' (best {state.best_val_loss:.4f}, {state.bad_validations}/{cfg.patience})'}")
        exhausted = state.bad_validations >= cfg.patience
        if agree(exhausted and objective != final_objective):
            state.final_phase = True  # the next step and validation use the final objective; its best starts anew
            if metrics:
                console.print(f"{cfg.model}: patience ended the {objective} phase at step {state.step}; "
                              f"{final_objective} from now on")
            return False
        return agree(exhausted and objective == final_objective)

    last_epoch = cfg.epochs if stop_after_epoch is None else min(cfg.epochs, stop_after_epoch)
    model.train()
    try:
        while state.epoch < last_epoch and state.stop_reason is None:
            epoch = state.epoch
            order = train_data.order(shuffle=True, seed=cfg.seed * 100_003 + epoch, max_samples=cfg.max_samples)[rank::world]
            order = order.to(device)
            n_batches = math.ceil(order.shape[0] / cfg.batch_size)
            win_loss, win_n, ep_loss, ep_n, t_ep, ep_samples = 0.0, 0, 0.0, 0, time.perf_counter(), 0
            with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                          TextColumn("loss {task.fields[loss]:.3f}  {task.fields[rate]:.0f} samples/s"),
                          TimeElapsedColumn(), console=console, disable=not progress or rank != 0, transient=False) as bar:
                task = bar.add_task(f"{cfg.model} epoch {epoch + 1}/{cfg.epochs}", total=n_batches, completed=state.batch,
                                    loss=float("nan"), rate=0.0)
                while state.batch < n_batches:
                    i = state.batch
                    batch = data.batch(order[i * cfg.batch_size:(i + 1) * cfg.batch_size], cfg.protocol).to(device)
                    with _autocast(cfg, device):
                        e = phase_epoch(epoch)
                        loss = step_model(batch, e, cfg.epochs) if step_model is not model else model.loss(batch, e, cfg.epochs)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
                    opt.step()
                    state.batch += 1
                    state.step += 1
                    state.samples += batch.size * world
                    ep_samples += batch.size * world
                    win_loss = win_loss + loss.detach().float() * batch.size  # a tensor: no device sync per step
                    win_n += batch.size
                    if cfg.budget_s is not None and agree(wall() >= cfg.budget_s):
                        state.stop_reason = "budget"
                    logged = state.step % cfg.log_every == 0 or state.batch == n_batches or state.stop_reason is not None
                    if logged or device.type == "cpu":
                        if not math.isfinite(float(loss.detach())) or not math.isfinite(float(win_loss)):
                            raise TrainingDiverged(
                                f"{cfg.model}: the training loss became {float(loss.detach())} at epoch {epoch + 1}, "
                                f"batch {i + 1} (run {cfg.run_id}); lower --lr (now {cfg.lr}) or check the input "
                                f"data; the last good checkpoint is {out / 'last.pt'}")
                    if logged:
                        mean = float(win_loss) / win_n
                        ep_loss, ep_n = ep_loss + mean * win_n, ep_n + win_n
                        if metrics:
                            metrics.row(state.step, state.samples, epoch + 1, "train", mean, lr_now(), wall())
                        bar.update(task, completed=state.batch, loss=ep_loss / ep_n,
                                   rate=ep_samples / (time.perf_counter() - t_ep))
                        win_loss, win_n = 0.0, 0
                    if cfg.val_every and state.samples >= state.next_val:
                        while state.next_val <= state.samples:
                            state.next_val += cfg.val_every
                        if validate(epoch, ep_loss / ep_n if ep_n else None) and state.stop_reason is None:
                            state.stop_reason = "early_stop"
                        checkpoint("last")
                    if state.stop_reason:
                        break
            if state.batch == n_batches:  # the epoch is complete
                state.epoch, state.batch = epoch + 1, 0
                if isinstance(sched, torch.optim.lr_scheduler.ExponentialLR):
                    sched.step()
                if not cfg.val_every and validate(epoch, ep_loss / ep_n if ep_n else None) and state.stop_reason is None:
                    state.stop_reason = "early_stop"
            if state.stop_reason == "budget" and state.last_val_step != state.step:
                validate(epoch, ep_loss / ep_n if ep_n else None)
            if rank == 0:
                console.print(f"{cfg.model} epoch {epoch + 1}: train {ep_loss / max(ep_n, 1):.4f}  "
                              f"({ep_samples / (time.perf_counter() - t_ep):.0f} samples/s)")
            if state.stop_reason is None and state.epoch >= cfg.epochs:
                state.stop_reason = "max_epochs"
            if state.stop_reason == "max_epochs" and state.last_val_step != state.step:
                validate(state.epoch - 1, ep_loss / ep_n if ep_n else None)
            state.train_seconds, t0 = wall(), time.perf_counter()
            checkpoint("last")
    finally:
        if metrics:
            metrics.close()
    return state
