"""What both flows share: I/O retries and the tracebacks kept out of expected errors."""

from __future__ import annotations

import logging
from typing import Any

import duckdb
from prefect.cache_policies import NO_CACHE

from pipelines.ingest import IngestError
from pipelines.stages.common import StageError
from schemas.warehouse import WarehouseError

EXPECTED_ERRORS = (WarehouseError, IngestError, StageError)
"""Bad input, a broken contract, a busy warehouse: reported by their message, which names the file, row and
column (or the table and rule), never by a traceback."""
_NOT_TRANSIENT = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)


def retry_on_io_error(task: Any, task_run: Any, state: Any) -> bool:
    """Retry a step only when it failed on I/O (a flaky disk or a briefly held DuckDB file lock)."""
    try:
        state.result()
    except _NOT_TRANSIENT:
        return False
    except (OSError, duckdb.IOException):
        return True
    except BaseException:
        return False
    return False


IO_RETRIES = dict(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error, cache_policy=NO_CACHE)
"""Task options: retried on I/O errors only; no cache key (the steps pass paths, and skips are decided by the
keys recorded in the warehouse, pipelines.etl)."""


class _ExpectedErrorsWithoutTraceback(logging.Filter):
    """Prefect's traceback of an expected error only buries its message."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if exc is not None and isinstance(exc, EXPECTED_ERRORS):
            record.exc_info = None
            record.exc_text = None
        return True


def quiet_expected_tracebacks() -> None:
    """Installs the filter on the handlers of Prefect's loggers (idempotent)."""
    for name in ("prefect", ""):
        for handler in logging.getLogger(name).handlers:
            if not any(isinstance(f, _ExpectedErrorsWithoutTraceback) for f in handler.filters):
                handler.addFilter(_ExpectedErrorsWithoutTraceback())

