"""How real is `ngsim synth`? Every realism statistic per site and period beside its facts value and band, and the
constant-velocity RMSE on the ETL's test split under the CS-LSTM protocol beside the published one.

    uv run python bench/realism.py                   # 3 simulated minutes per file
    uv run python bench/realism.py --minutes 15      # full NGSIM scale (several minutes on 2 cores)

Steps: `ngsim synth` (fhwa-txt, default measurement errors) into a temporary folder, `ngsim etl` on it, then the
statistics of pipelines.synth.realism on each file's raw rows (read back from the warehouse's raw.trajectories,
i.e. from the written files) and trajmodel's `cv` model scored on splits/test (CS-LSTM protocol: 3 s history,
5 s future at 0.2 s steps). Targets: ``shared/spec/ngsim-traffic-facts.md`` (section in the table).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import duckdb  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipelines.synth.cli import run_dataset  # noqa: E402
from pipelines.synth.realism import period_results  # noqa: E402
from pipelines.synth.sites import SITES  # noqa: E402
from trajmodel.data import fut_len, open_split  # noqa: E402
from trajmodel.evaluate import score  # noqa: E402
from trajmodel.models import build_model  # noqa: E402

PUBLISHED_CV_M = (0.73, 1.78, 3.13, 4.78, 6.68)
"""Constant-velocity RMSE at 1-5 s under the CS-LSTM protocol, m (Deo and Trivedi 2018, Table 1; the issue's
target, ±15 %)."""
CV_TOLERANCE = 0.15


def cv_rmse(warehouse: Path) -> tuple[np.ndarray, int]:
    """RMSE (m) of the `cv` model at 1..5 s on the test split (CS-LSTM protocol) and the sample count."""
    data, _ = open_split(warehouse, "test")
    model = build_model("cv", fut_len("cs"))
    errors = score(model, data, "cs", torch.device("cpu"))
    rmse = errors.rmse_m()
    return rmse[4::5][:5], int(errors.count[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the raw files and warehouse here")
    ap.add_argument("--no-cv", action="store_true", help="skip the constant-velocity RMSE")
    ap.add_argument("--reuse", action="store_true",
                    help="with --keep: reuse the warehouse a previous run left there (no simulation, no ETL)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        raw, wh = root / "raw", root / "warehouse"
        if not (args.reuse and args.keep and (wh / "ngsim.duckdb").exists()):
            t0 = time.perf_counter()
            run_dataset(raw, seed=args.seed, minutes=args.minutes, fmt="fhwa-txt")
            print(f"simulated {args.minutes:g} min per file (seed {args.seed}) in {time.perf_counter() - t0:.0f} s; "
                  f"load average {os.getloadavg()[0]:.2f}", flush=True)
            ngsim = Path(sys.executable).with_name("ngsim")
            t1 = time.perf_counter()
            etl = subprocess.run([str(ngsim), "etl", "--raw", str(raw), "--warehouse", str(wh)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            if etl.returncode != 0:  # say why, instead of a bare CalledProcessError
                sys.exit(f"ngsim etl --raw {raw} --warehouse {wh} exited {etl.returncode}; its last stderr lines:\n"
                         + "\n".join(etl.stderr.splitlines()[-30:]))
            print(f"ETL in {time.perf_counter() - t1:.0f} s", flush=True)
        con = duckdb.connect(str(wh / "ngsim.duckdb"), read_only=True)
        results = []
        for site, s in SITES.items():
            for p in s.periods:
                df = con.sql("select * exclude (dataset_id, location, period, source_file, line_number) "
                             f"from raw.trajectories where dataset_id = {int(p.dataset_id)} "
                             "order by vehicle_id, frame_id").pl()
                results += period_results(df, site, p.index)
        con.close()
        cv = None if args.no_cv else cv_rmse(wh)

    print(f"\n| site | period | statistic | value | facts | section | band | pass |\n|---|---|---|---|---|---|---|---|")
    for r in results:
        t = r.target
        unit = f" {t.unit}" if t.unit else ""
        value = f"{r.value:.3g}{unit}" if np.isfinite(r.value) else "too few samples"
        print(f"| {r.site} | {r.period} | {t.name} | {value} | {t.facts} | {t.section} | "
              f"{t.lo:.3g}-{t.hi:.3g} | {'pass' if r.passed else 'FAIL'} |")
    passed = sum(r.passed for r in results)
    print(f"\n{passed} of {len(results)} statistics within their band")
    if cv is not None:
        rmse, n = cv
        print(f"\nconstant velocity, CS-LSTM protocol, test split ({n:,} samples), RMSE in m at 1-5 s:")
        ok = 0
        for k, (got, pub) in enumerate(zip(rmse, PUBLISHED_CV_M), start=1):
            inside = abs(got / pub - 1) <= CV_TOLERANCE
            ok += inside
            print(f"  {k} s: {got:.2f} m (published {pub:.2f}, {100 * (got / pub - 1):+.0f} %) "
                  f"{'pass' if inside else 'FAIL'}")
        print(f"  {ok} of 5 horizons within ±{CV_TOLERANCE:.0%}")


if __name__ == "__main__":
    main()
