"""Everything that knows of Prefect: the API and local server (server.py), the ngsim-etl flow (etl_flow.py),
the trajmodel-eval flow (eval_flow.py) and `ngsim serve` (serve.py). The run sequence itself is
:mod:`pipelines.etl`, which knows nothing of Prefect."""
