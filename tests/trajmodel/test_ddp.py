from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from trajmodel.runs import get_run, run_dir
from trajmodel.train import load_checkpoint


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_data_parallel_two_cpu_processes(sim_warehouse):
    """`trajmodel train --nproc 2` spawns torchrun (gloo); both ranks see half the samples, rank 0 writes."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])}
    cmd = [sys.executable, "-m", "trajmodel.cli", "train", "--warehouse", str(sim_warehouse), "--model", "sta-lstm",
           "--epochs", "1", "--max-samples", "256", "--batch-size", "64", "--device", "cpu", "--no-progress",
           "--run-id", "ddp-run", "--nproc", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=220)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    run = get_run(sim_warehouse, "ddp-run")
    assert run["status"] == "finished"
    ckpt = load_checkpoint(run_dir(sim_warehouse, "ddp-run") / "last.pt", "sta-lstm")
    assert ckpt["state"]["samples"] == 256  # 128 per rank, counted over both
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values())
