"""Training samples of one published split, as tensors, and batches built from them by vectorised gather.

What a batch holds (the reference ``ngsimDataset.collate_fn``, spec section 3; time-major, feet, no normalisation):

- ``hist`` (16, B, 2): the target's positions at t-3.0 s ... t every 0.2 s, relative to its position at t
  (so ``hist[-1] == 0``). Channel 0 = lateral ``local_x``, channel 1 = longitudinal ``local_y``.
- ``nbrs`` (16, Nn, 2): the histories of every kept neighbour of the batch, in the target's frame at t, ordered
  by sample then grid index 0..38. A neighbour is dropped (its grid id is non-zero but it gets no row) when it
  is not a vehicle of this split or has under 3 s (30 frames) of track before t (spec section 3, item 11 of 10).
- ``mask`` (B, 3, 13, 64) bool: True at ``[b, lane, cell, :]`` for each kept neighbour; ``masked_scatter`` of the
  neighbour encodings fills it in the same order as ``nbrs`` (grid index = lane * 13 + cell).
- ``lat`` (B, 3) one-hot (keep, left, right), ``lon`` (B, 2) one-hot (normal, braking), float32.
- ``fut`` (T, B, 2): positions at t+0.2 s ... relative to the position at t; T = 5 (1 s, STA-LSTM protocol,
  ``t_f`` = 10 frames) or 25 (5 s, CS-LSTM protocol, ``t_f`` = 50). ``op_mask`` (T, B, 2) is 1 where the step
  exists (futures are cut where the track ends; spec 2.6) and 0 elsewhere (``fut`` is 0 there).

Track rows are addressed by index, as the reference does (``track[i-30 : i+1 : 2]``), not by frame number; the
sorted key (dataset, vehicle, frame) tells whether an index still belongs to the same vehicle.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import polars as pl
import torch

from schemas.splits import GRID_COLUMNS
from schemas.warehouse import SPLITS, Warehouse, WarehouseError

HIST_FRAMES = 30  # t_h: 3 s at 10 Hz
STEP = 2  # d_s: downsampling to 5 Hz (0.2 s)
HIST_LEN = HIST_FRAMES // STEP + 1  # 16 points
PROTOCOL_FUT_FRAMES = {"sta": 10, "cs": 50}  # t_f: 1 s (STA-LSTM) or 5 s (CS-LSTM)
GRID_LANES, GRID_CELLS = 3, 13
ENC_SIZE = 64  # depth of the reference mask (encoder size)

# key = dataset << 56 | vehicle << 28 | frame; vehicles and frames stay far below 2**28 in NGSIM
_VEH_SHIFT, _DS_SHIFT = 28, 56
_LIMIT = 1 << 28


def fut_len(protocol: str) -> int:
    """Number of 0.2 s future steps of a protocol: 5 for ``sta``, 25 for ``cs``."""
    if protocol not in PROTOCOL_FUT_FRAMES:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {sorted(PROTOCOL_FUT_FRAMES)}")
    return PROTOCOL_FUT_FRAMES[protocol] // STEP


@dataclass
class Batch:
    """One mini-batch in the reference collate layout (see the module docstring). Feet."""

    hist: torch.Tensor
    nbrs: torch.Tensor
    mask: torch.Tensor
    lat: torch.Tensor
    lon: torch.Tensor
    fut: torch.Tensor
    op_mask: torch.Tensor
    index: torch.Tensor  # (B,) sample row numbers in the split's samples.parquet

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    @property
    def size(self) -> int:
        return int(self.hist.shape[1])


def _key(ds: np.ndarray, veh: np.ndarray, frame: np.ndarray) -> np.ndarray:
    return (ds.astype(np.int64) << _DS_SHIFT) | (veh.astype(np.int64) << _VEH_SHIFT) | frame.astype(np.int64)


_BATCH_TENSORS = ("xy", "target_row", "hist_ok", "fut_avail", "nbr_rows", "lat_onehot", "lon_onehot")


class SplitData:
    """One split of the published warehouse, read once into memory: track positions and the samples.

    ``xy`` (rows, 2) float32 ft: every track row of the split's vehicles, sorted by (dataset, vehicle, frame);
    ``key`` (rows,) int64 sorted key of those rows; ``target_row`` (N,) index of each sample's own row;
    ``nbr_rows`` (N, 39) int32 track row of each grid neighbour at t, -1 where empty or dropped (about 160 bytes
    per sample: 0.9 GB for the full NGSIM train split);
    ``lat``/``lon`` (N,) class numbers 0-based (lateral 0 keep, 1 left, 2 right; longitudinal 0 normal, 1 braking).
    """

    def __init__(self, folder: Path, split: str) -> None:
        self.folder = Path(folder)
        self.split = split
        sdir = self.folder / split
        for name in ("samples.parquet", "tracks.parquet"):
            if not (sdir / name).exists():
                raise WarehouseError(f"{sdir / name} is missing: the published split version {self.folder} is incomplete")
        tracks = pl.read_parquet(sdir / "tracks.parquet", columns=["dataset_id", "vehicle_id", "frame_id", "local_x", "local_y"])
        samples = pl.read_parquet(
            sdir / "samples.parquet",
            columns=["dataset_id", "vehicle_id", "frame_id", "lateral", "longitudinal", *GRID_COLUMNS],
        )
        if samples.height == 0:
            raise WarehouseError(f"{sdir / 'samples.parquet'} has no rows: split {split!r} is empty, nothing to train or evaluate on")
        t_ds = tracks["dataset_id"].to_numpy()
        t_v = tracks["vehicle_id"].to_numpy()
        t_f = tracks["frame_id"].to_numpy()
        if t_v.max(initial=0) >= _LIMIT or t_f.max(initial=0) >= _LIMIT or t_f.min(initial=0) < 0:
            raise WarehouseError(f"{sdir / 'tracks.parquet'}: vehicle_id or frame_id outside 0..2**28")
        key = _key(t_ds, t_v, t_f)
        if key.size > 1 and np.any(np.diff(key) < 0):
            bad = int(np.argmax(np.diff(key) < 0)) + 1
            raise WarehouseError(
                f"{sdir / 'tracks.parquet'} row {bad}: not sorted by (dataset_id, vehicle_id, frame_id) as schemas/splits.py requires"
            )
        self.key = torch.from_numpy(key)
        self.xy = torch.from_numpy(np.stack([tracks["local_x"].to_numpy(), tracks["local_y"].to_numpy()], 1).astype(np.float32))

        s_ds = samples["dataset_id"].to_numpy().astype(np.int64)
        s_frame = samples["frame_id"].to_numpy()
        s_key = _key(s_ds, samples["vehicle_id"].to_numpy(), s_frame)
        row = np.searchsorted(key, s_key, side="left")
        found = (row < key.size) & (key[np.minimum(row, key.size - 1)] == s_key)
        if not found.all():
            bad = int(np.argmin(found))
            raise WarehouseError(
                f"{sdir / 'samples.parquet'} row {bad}: (dataset_id, vehicle_id, frame_id) = "
                f"{samples.row(bad)[:3]} has no row in tracks.parquet"
            )
        # per track row: first and one-past-last row of its vehicle (rows of a vehicle are contiguous in the key order)
        veh = key >> _VEH_SHIFT
        new_veh = np.r_[True, veh[1:] != veh[:-1]]
        pos = np.arange(key.size, dtype=np.int64)
        veh_start = np.maximum.accumulate(np.where(new_veh, pos, 0))
        veh_end = np.r_[np.flatnonzero(new_veh)[1:], key.size][np.cumsum(new_veh) - 1]

        self.target_row = torch.from_numpy(row.astype(np.int64))
        # the reference's getHistory gives the target an empty (zero) history when it has < 30 earlier rows
        self.hist_ok = torch.from_numpy(row - HIST_FRAMES >= veh_start[row])
        self.fut_avail = torch.from_numpy(((veh_end[row] - row - 1) // STEP).astype(np.int64))  # 0.2 s steps left

        # neighbours, once: the track row of (dataset, id, t) in this split, or -1 when the reference drops it
        # (not a vehicle of this split, or under 30 earlier rows); first match tolerates duplicate frames
        grid = samples.select(GRID_COLUMNS).to_numpy()  # (N, 39) Int32 ids; no wide temporaries (memory is slow here)
        nbr_rows = np.full(grid.shape, -1, dtype=np.int32 if key.size < 2**31 else np.int64)
        b_i, c_i = np.nonzero(grid)
        nkey = _key(s_ds[b_i], grid[b_i, c_i], s_frame[b_i])
        npos = np.minimum(np.searchsorted(key, nkey), key.size - 1)
        keep = (key[npos] == nkey) & (npos - HIST_FRAMES >= veh_start[npos])
        nbr_rows[b_i[keep], c_i[keep]] = npos[keep]
        self.nbr_rows = torch.from_numpy(nbr_rows)
        self.dataset = torch.from_numpy(s_ds)
        lat = samples["lateral"].to_numpy().astype(np.int64) - 1
        lon = samples["longitudinal"].to_numpy().astype(np.int64) - 1
        if lat.min() < 0 or lat.max() > 2 or lon.min() < 0 or lon.max() > 1:
            bad = int(np.argmax((lat < 0) | (lat > 2) | (lon < 0) | (lon > 1)))
            raise WarehouseError(f"{sdir / 'samples.parquet'} row {bad}: lateral must be 1..3 and longitudinal 1..2")
        self.lat = torch.from_numpy(lat)
        self.lon = torch.from_numpy(lon)
        self.lat_onehot = torch.nn.functional.one_hot(self.lat, 3).to(torch.float32)
        self.lon_onehot = torch.nn.functional.one_hot(self.lon, 2).to(torch.float32)

    def __len__(self) -> int:
        return int(self.target_row.shape[0])

    # -- the batch ----------------------------------------------------------------------------------
    def to(self, device: torch.device | str) -> "SplitData":
        """A copy whose batch tensors (``xy``, ``target_row``, ``hist_ok``, ``fut_avail``, ``nbr_rows``, the
        one-hot labels) live on ``device``: :meth:`batch` then gathers on that device (the CUDA training path,
        no host-to-device copy per batch). ``key``, ``dataset``, ``lat`` and ``lon`` stay on the CPU.
        About 180 bytes per sample, 1.1 GB for the full NGSIM train split."""
        moved = copy.copy(self)
        for name in _BATCH_TENSORS:
            setattr(moved, name, getattr(self, name).to(device))
        return moved

    def batch(self, index: torch.Tensor, protocol: str = "sta") -> Batch:
        """The batch of samples ``index`` (1-D int64), built with tensor gathers only, on the device the split's
        tensors live on (see :meth:`to`)."""
        dev = self.xy.device
        index = index.to(dev, torch.int64)
        n_fut = fut_len(protocol)
        b = index.shape[0]
        row = self.target_row[index]  # (B,)
        ref = self.xy[row]  # (B, 2) the target's position at t
        offs = torch.arange(-HIST_FRAMES, 1, STEP, device=dev)  # -30, -28, ..., 0

        h_rows = (row[:, None] + offs[None, :]).clamp(min=0)  # (B, 16)
        hist = (self.xy[h_rows] - ref[:, None, :]) * self.hist_ok[index][:, None, None]
        hist = hist.transpose(0, 1).contiguous()

        # future: rows i+2, i+4, ... while the track lasts
        k = torch.arange(1, n_fut + 1, device=dev)
        f_ok = k[None, :] <= self.fut_avail[index][:, None]  # (B, T)
        f_rows = (row[:, None] + STEP * k[None, :]).clamp(max=self.xy.shape[0] - 1)
        fut = ((self.xy[f_rows] - ref[:, None, :]) * f_ok[..., None]).transpose(0, 1).contiguous()
        op_mask = f_ok.T[..., None].expand(n_fut, b, 2).to(torch.float32).contiguous()

        nr = self.nbr_rows[index]  # (B, 39)
        keep = nr >= 0
        kb, kc = keep.nonzero(as_tuple=True)  # row-major: sample order, then grid index
        n_rows = nr[kb, kc].to(torch.int64)[:, None] + offs[None, :]  # (Nn, 16)
        nbrs = (self.xy[n_rows] - ref[kb][:, None, :]).transpose(0, 1).contiguous()
        mask = keep.view(b, GRID_LANES, GRID_CELLS, 1).expand(b, GRID_LANES, GRID_CELLS, ENC_SIZE).contiguous()
        return Batch(hist=hist, nbrs=nbrs, mask=mask, lat=self.lat_onehot[index], lon=self.lon_onehot[index],
                     fut=fut, op_mask=op_mask, index=index)

    def batches(
        self,
        batch_size: int,
        protocol: str = "sta",
        *,
        shuffle: bool = False,
        seed: int = 0,
        max_samples: int | None = None,
        rank: int = 0,
        world: int = 1,
    ) -> Iterator[Batch]:
        """Batches over the split: a seeded permutation when ``shuffle`` (the same on every rank), cut to
        ``max_samples``, then every ``world``-th sample for ``rank`` (data-parallel sharding)."""
        order = self.order(shuffle=shuffle, seed=seed, max_samples=max_samples)
        order = order[rank::world]
        for start in range(0, order.shape[0], batch_size):
            yield self.batch(order[start:start + batch_size], protocol)

    def order(self, *, shuffle: bool, seed: int = 0, max_samples: int | None = None) -> torch.Tensor:
        """Sample order of one pass. Without shuffle and with a cap, an evenly spaced, deterministic subset."""
        n = len(self)
        if shuffle:
            g = torch.Generator().manual_seed(seed)
            order = torch.randperm(n, generator=g)
            return order[:max_samples] if max_samples else order
        if max_samples and max_samples < n:
            return torch.linspace(0, n - 1, max_samples).round().to(torch.int64)
        return torch.arange(n)


def open_split(warehouse_dir: Path, split: str) -> tuple[SplitData, dict]:
    """The published split ``split`` of the warehouse (read once per process and version) and the manifest."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    wh = Warehouse(warehouse_dir)
    if not wh.root.is_dir():
        raise WarehouseError(f"warehouse folder {wh.root} does not exist; run `ngsim etl --warehouse {wh.root}` first")
    folder = wh.current_splits()
    manifest = wh.splits_manifest()
    key = (str(folder), split)
    if key not in _CACHE:
        for stale in [k for k in _CACHE if k[0] != str(folder)]:  # a newer version was published
            del _CACHE[stale]
        _CACHE[key] = SplitData(folder, split)
    return _CACHE[key], manifest


# Splits read in this process, by (version folder, split): a published version never changes, so train-all and
# repeated evaluations read each split once.
_CACHE: dict[tuple[str, str], SplitData] = {}
