"""The raw folder: which of its entries are raw data, and the error of a file that cannot be ingested.

Standard library only, so that `ngsim etl` checks the folder before it launches a Prefect server or imports the
pipeline (:mod:`pipelines.cli`): a missing, empty or unreadable raw folder is told at once. The folder is listed
once per run, and that listing is what the step keys hash and what the ingest plans (:mod:`pipelines.etl`).
"""

from __future__ import annotations

import stat
from pathlib import Path


class IngestError(ValueError):
    """A raw file that cannot be ingested; the message names the file, and where it applies the line, the
    column and what was expected."""


def list_raw_files(raw_dir: Path) -> list[Path]:
    """The files of the raw folder, sorted by name. Hidden names are not raw data; every other entry must be a
    regular, readable file, and there must be at least one (IngestError naming the folder or the entry)."""
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        what = "is not a folder" if raw_dir.exists() else "does not exist"
        raise IngestError(
            f"raw folder {raw_dir} {what}; put the NGSIM files there or run `ngsim synth --out {raw_dir}`"
        )
    try:
        entries = sorted(p for p in raw_dir.iterdir() if not p.name.startswith("."))
    except OSError as exc:
        raise IngestError(f"raw folder {raw_dir} cannot be listed ({exc.strerror or exc})") from None
    if not entries:
        raise IngestError(
            f"raw folder {raw_dir} holds no files; expected the six NGSIM files (trajectories-*.txt, under "
            f"their download names) or a combined CSV: `ngsim download --raw {raw_dir}` fetches them"
        )
    for p in entries:
        require_readable_file(p)
    return entries


def require_readable_file(path: Path) -> None:
    """IngestError unless ``path`` is a regular file this process can read: a folder, a device, a socket, a
    dangling link or an unreadable file in the raw folder would otherwise drop its dataset in silence."""
    remedy = "every entry of the raw folder must be a regular, readable NGSIM file (hidden names excepted)"
    try:
        mode = path.stat().st_mode  # follows a symlink to its target
        if stat.S_ISREG(mode):
            with open(path, "rb") as fh:
                fh.read(1)
            return
    except OSError as exc:
        raise IngestError(f"{path}: cannot be read ({exc.strerror or exc}); {remedy}") from None
    kind = "a folder" if stat.S_ISDIR(mode) else "not a regular file"
    raise IngestError(f"{path} is {kind}; {remedy}: move it out of the raw folder")
