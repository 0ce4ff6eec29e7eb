"""Training throughput (samples/s: batch + forward + backward + Adam step) of every trainable model, each beside
the reference path in the same run, on the same batches.

    .venv/bin/python bench/train_speed.py --warehouse warehouse [--models sta-lstm,cs-lstm] [--steps 20]

The reference path is what the reference code does per batch: the per-sample loader port
(tests/trajmodel/reference_loader.py, ``__getitem__`` per sample + ``collate_fn``) feeding the same model class,
batch 128, with torch's default float handling (denormals computed, not flushed). Our path: the vectorised
gather of trajmodel.data and ``torch.set_flush_denormal(True)``. Both use the same CPU threads.

Method: both paths start from the same weights, warmed up by ``--warmup`` steps at ``--lr`` (1e-2, the quick
recipe: it saturates LSTM gates, where denormals appear), then take the same ``--steps`` batches with the steps of
the two paths interleaved (ref, ours, ref, ours, ...) so that the load of a shared machine falls on both alike.
Printed per model: samples/s of each path, the ratio, and the mean training loss of each path over the timed
steps (ft^2; the two follow the same batches from the same weights, so they agree unless flushing changed
something), with the load average before and after. On CUDA (when available) our path is also timed on the
device: the split's tensors on the GPU, bf16 autocast, at the batch sizes of ``--cuda-batches``.

Measured 2026-12-16 on the shared 2-core CPU (no GPU lent), demo warehouse /work/demo-wh3 (data_version
42a195b6a7a6fd0d, simulator 2.0, 1,470,345 train samples), ``--steps 15 --warmup 200``, 1 CPU thread (the
free-core default: 2 cores less the load average, rounded). The reference path runs the same model class, so a
cheaper model raises the ratio too: the hybrid's own rate is the figure to compare across versions.

    model        before (9845d91^), load 0.70 -> 1.22      after (11130e0), load 2.70 -> 1.10
                 ours/s  ref/s  ratio                      ours/s  ref/s  ratio
    hybrid          445    202   2.2x                         934    232   4.0x
    sta-lstm      1,406    344   4.1x                       1,242    320   3.9x
    cs-lstm       1,435    267   5.4x                       1,153    240   4.8x
    cs-lstm-m     1,488    334   4.5x                       1,351    320   4.2x
    sa-lstm       1,778    278   6.4x                       1,412    246   5.7x
    naive-lstm    7,579  1,516   5.0x                       6,510  1,348   4.8x

An earlier "after" run (5b4e188, same hybrid code) at load 6.18 -> 7.15 from the other jobs gave hybrid 630 vs
161 (3.9x), sta-lstm 3.9x, cs-lstm 5.3x, cs-lstm-m 4.5x, sa-lstm 6.3x, naive-lstm 4.0x.
The hybrid alone after the change, at load 1.22 -> 1.12 (``--models hybrid``): 1,035 ours vs 242 ref, 4.3x
(before: 445 vs 202). The change (hybrid.py, 9845d91): pool "last" computes only the step-t query of the last
Transformer layer, and the shared encoder runs once over targets and neighbours; same maths
(tests/trajmodel/test_hybrid_fast.py checks outputs, weights and gradients; trained side by side from the same
weights, old and new code give the same loss to 5-6 digits for the first ~25 steps at lr 1e-2), but the float
rounding differs, so after 200 warm-up steps at lr 1e-2 the hybrid's loss (12.343) is not the old run's (9.330).
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "trajmodel"))

from reference_loader import ReferenceDataset  # noqa: E402
from schemas.warehouse import Warehouse  # noqa: E402
from trajmodel.data import Batch, open_split  # noqa: E402
from trajmodel.models import MODELS, build_model, count_parameters  # noqa: E402
from trajmodel.train import cpu_threads  # noqa: E402

NEIGHBOUR_MODELS = {"sta-lstm", "cs-lstm", "cs-lstm-m", "sa-lstm", "hybrid"}


def reference_batch(ref: ReferenceDataset, index: torch.Tensor) -> Batch:
    hist, nbrs, mask, lat, lon, fut, op_mask = ref.collate_fn([ref[int(i)] for i in index])
    return Batch(hist=hist, nbrs=nbrs, mask=mask.bool(), lat=lat, lon=lon, fut=fut, op_mask=op_mask, index=index)


def step(model, opt, batch: Batch) -> float:
    loss = model.loss(batch, 0, 1)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
    opt.step()
    return float(loss.detach())


def compare(name: str, data, ref: ReferenceDataset, batches: list[torch.Tensor], warmup: list[torch.Tensor], lr: float) -> dict:
    torch.manual_seed(0)
    ours = build_model(name)
    opt = torch.optim.Adam(ours.parameters(), lr=lr)
    torch.set_flush_denormal(True)
    for index in warmup:  # warm-up through the fast path; the reference path starts from the same state
        step(ours, opt, data.batch(index))
    theirs = copy.deepcopy(ours)
    opt_ref = torch.optim.Adam(theirs.parameters(), lr=lr)
    opt_ref.load_state_dict(copy.deepcopy(opt.state_dict()))
    t_ours = t_ref = 0.0
    loss_ours = loss_ref = 0.0
    for index in batches:
        torch.set_flush_denormal(False)
        t = time.perf_counter()
        loss_ref += step(theirs, opt_ref, reference_batch(ref, index))
        t_ref += time.perf_counter() - t
        torch.set_flush_denormal(True)
        t = time.perf_counter()
        loss_ours += step(ours, opt, data.batch(index))
        t_ours += time.perf_counter() - t
    n = sum(len(b) for b in batches)
    return {"ours": n / t_ours, "ref": n / t_ref, "loss_ours": loss_ours / len(batches), "loss_ref": loss_ref / len(batches)}


def cuda_rate(name: str, data, batch_size: int, steps: int, lr: float) -> float:
    dev = torch.device("cuda")
    gpu = data.to(dev)
    torch.manual_seed(0)
    model = build_model(name).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    g = torch.Generator(device=dev).manual_seed(0)
    for i in range(steps + 5):
        if i == 5:
            torch.cuda.synchronize()
            t0 = time.perf_counter()
        batch = gpu.batch(torch.randint(0, len(data), (batch_size,), generator=g, device=dev))
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss = model.loss(batch, 0, 1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
        opt.step()
    torch.cuda.synchronize()
    return steps * batch_size / (time.perf_counter() - t0)


def main() -> None:
    trainable = [m for m in MODELS if count_parameters(build_model(m)) > 0]
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", default="warehouse")
    ap.add_argument("--models", default=",".join(trainable))
    ap.add_argument("--steps", type=int, default=20, help="timed batches per path and model")
    ap.add_argument("--warmup", type=int, default=30, help="untimed batches before timing (fast path)")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-2)
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (default: trajmodel.train.cpu_threads())")
    ap.add_argument("--cuda-batches", default="128,4096,16384")
    a = ap.parse_args()
    models = [m for m in a.models.split(",") if m]
    unknown = [m for m in models if m not in trainable]
    if unknown or a.steps < 1 or a.warmup < 0 or a.batch_size < 1:
        sys.exit(f"--models must name trainable models ({', '.join(trainable)}); --steps, --batch-size >= 1, --warmup >= 0")
    threads = cpu_threads(a.threads)
    torch.set_num_threads(threads)
    data, manifest = open_split(a.warehouse, "train")
    t = time.perf_counter()
    ref = ReferenceDataset(Warehouse(a.warehouse).current_splits() / "train", t_f=10)
    ref_load = time.perf_counter() - t
    g = torch.Generator().manual_seed(0)
    draw = lambda k: [torch.randint(0, len(data), (a.batch_size,), generator=g) for _ in range(k)]  # noqa: E731
    warmup, batches = draw(a.warmup), draw(a.steps)
    load0 = os.getloadavg()
    print(f"train split of {manifest.get('data_version')}: {len(data):,} samples; batch {a.batch_size}, {a.warmup} warm-up + "
          f"{a.steps} timed steps per path, lr {a.lr:g}, {threads} CPU thread(s) of {len(os.sched_getaffinity(0))}; "
          f"reference tracks dict built in {ref_load:.1f} s; load average {load0[0]:.2f}")
    print(f"{'model':11s} {'params':>9s} {'ours/s':>9s} {'ref/s':>9s} {'ratio':>6s}  {'loss ours':>10s} {'loss ref':>10s}")
    for m in models:
        r = compare(m, data, ref, batches, warmup, a.lr)
        goal = "  (goal >= 3x)" if m in NEIGHBOUR_MODELS else ""
        print(f"{m:11s} {count_parameters(build_model(m)):>9,} {r['ours']:>9,.0f} {r['ref']:>9,.0f} {r['ours'] / r['ref']:>5.1f}x"
              f"  {r['loss_ours']:>10.3f} {r['loss_ref']:>10.3f}{goal}", flush=True)
    load1 = os.getloadavg()
    print(f"load average {load0[0]:.2f} -> {load1[0]:.2f} (1 min), {load1[1]:.2f} (5 min)")
    if torch.cuda.is_available():
        print(f"CUDA ({torch.cuda.get_device_name()}), our path, bf16 autocast, split tensors on the device:")
        for m in models:
            for bs in (int(x) for x in a.cuda_batches.split(",")):
                print(f"{m:11s} batch {bs:>6,}: {cuda_rate(m, data, bs, a.steps, a.lr):12,.0f} samples/s", flush=True)


if __name__ == "__main__":
    main()
