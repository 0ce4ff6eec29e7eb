"""`train-all`: every model trained once with the benchmark's recipe, evaluated on the same test samples, compared.

It is `trajmodel benchmark` with one seed and without the statistics: the recipe (:data:`trajmodel.benchmark.RECIPES`,
"quick" by default) and the budget (minutes of training in total, split equally over the learned models' runs) are
the benchmark's, through :func:`trajmodel.benchmark.train_config`; there are no constants of its own. Each run is
scored by ``evaluate_run`` (eval.results, reports/<run id>/), and the CLI prints ``compare`` beside the published
numbers. ``epochs``, ``max_samples`` and ``lr``, when given, replace the recipe's values for every learned model.
One seed ranks nothing (run-to-run spread is as large as the published gaps): `trajmodel benchmark` does that.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from trajmodel.benchmark import DEFAULT_BUDGET_MIN, BenchmarkConfig, train_config
from trajmodel.evaluate import evaluate_run
from trajmodel.models import build_model, count_parameters
from trajmodel.train import train

ORDER = ["cv", "physics-notebook", "naive-lstm", "sa-lstm", "cs-lstm", "cs-lstm-m", "sta-lstm", "hybrid"]


def train_all(warehouse_dir: Path, *, models: list[str] | None = None, recipe: str = "quick",
              budget_min: float | None = DEFAULT_BUDGET_MIN, epochs: int | None = None, max_samples: int | None = None,
              lr: float | None = None, eval_samples: int | None = None, device: str = "auto", seed: int = 0,
              progress: bool = True, log: Callable[[str], None] = print) -> list[dict]:
    """Trains and evaluates each model in turn; returns the evaluation dicts (see evaluate_run). Every
    configuration is built (and checked) before the first run starts."""
    names = models or list(ORDER)
    bench = BenchmarkConfig(warehouse=str(warehouse_dir), models=names, seeds=1, seed=seed, recipe=recipe,
                            budget_min=budget_min or None, device=device)
    bench.validate()
    learned = [n for n in names if count_parameters(build_model(n)) > 0]
    budget_s = bench.budget_s_per_run(len(learned))
    overrides = {k: v for k, v in (("epochs", epochs), ("max_samples", max_samples), ("lr", lr)) if v is not None}
    configs = [replace(train_config(bench, n, seed, budget_s), **overrides) if n in learned
               else train_config(bench, n, seed, None) for n in names]
    log(f"train-all: {len(names)} model(s), recipe {recipe}"
        + (f" with {overrides}" if overrides else "")
        + f", {'no time limit' if budget_s is None else f'{budget_s:.0f} s of training per learned model'}")
    results = []
    for cfg in configs:
        run_id = train(cfg, progress=progress)
        res = evaluate_run(warehouse_dir, run_id, "test", max_samples=eval_samples, device=device)
        unit = "ft" if cfg.model == "physics-notebook" else "m"
        last = res["rmse_ft"][-1] if unit == "ft" else res["rmse_m"][-1]
        log(f"{cfg.model}: RMSE at {res['horizon_s'][-1]:g} s = {last:.4f} {unit} ({res['n_samples']} test samples)")
        results.append(res)
    return results
