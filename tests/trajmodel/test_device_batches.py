"""The device path (SplitData.to): batches gathered from the split's tensors on a device equal, tensor for
tensor, the batches of the CPU loader. On a machine without CUDA only the CPU copy is checked."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

from trajmodel.data import open_split

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"))]


@pytest.mark.parametrize("device", DEVICES)
def test_device_gather_gives_identical_batches(sim_warehouse_master, device):
    data, _ = open_split(sim_warehouse_master, "train")
    moved = data.to(device)
    assert moved.xy.device.type == device and moved.nbr_rows.dtype == data.nbr_rows.dtype
    assert data.xy.device.type == "cpu" and moved.key is data.key  # the original is left on the CPU
    order = data.order(shuffle=True, seed=11)
    lonely = torch.nonzero((data.nbr_rows < 0).all(1)).squeeze(1)  # samples without a kept neighbour
    assert lonely.numel() > 0
    picks = [order[:128], order[128:131], lonely[:40], order[-1:], torch.cat([lonely[:5], order[:5]])]
    for protocol in ("sta", "cs"):
        for index in picks:
            ref = data.batch(index, protocol)
            got = moved.batch(index.to(device, torch.int32), protocol)
            for f in fields(ref):
                a, b = getattr(ref, f.name), getattr(got, f.name)
                assert b.device.type == device, f.name
                assert a.dtype == b.dtype and torch.equal(a, b.cpu()), f"{f.name} differs ({protocol})"
