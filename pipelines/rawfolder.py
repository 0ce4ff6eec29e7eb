"""The raw folder: which of its entries are raw data, which layout each file is in, and the error of a file
that cannot be ingested.

Standard library only, so that `ngsim etl` checks the folder before it launches a Prefect server or imports the
pipeline (:mod:`pipelines.cli`): a missing, empty or unreadable raw folder, and a file in none of the known
layouts (:data:`schemas.headers.LAYOUTS`, told from its first bytes by :func:`detect_layout`), are told at once.
The folder is listed once per run, and that listing is what the step keys hash and what the ingest plans
(:mod:`pipelines.etl`); the ingest checks the layouts again (:func:`raw_layouts`) when a deployment run starts
without the CLI. An FHWA-layout file must carry the download name of the period it holds: a name that is none
of the six, and a file whose first rows are recorded at another period's start (the US-101 07:50 file under an
I-80 name, two periods' files swapped), are told here too.
"""

from __future__ import annotations

import re
import stat
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from schemas.headers import (
    DATAGOV_HEADER, DATASETS, FHWA_HEADER, LAYOUTS, NOMINAL_START, NOMINAL_START_MS, PDT,
    nearest_period,
)

HEAD_BYTES = 64 * 1024
"""How much of a raw file its layout is told from, counted from its first byte that is not blank
(:func:`detect_layout` needs a few kB)."""
HEAD_LINES = 50
"""The lines that are not blank :func:`detect_layout` looks at."""
_NOT_BLANK = re.compile(rb"\S")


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


@dataclass(frozen=True)
class Layout:
    """A recognised layout: its name, its columns in file order (contract names; 'location' for the combined
    CSV's Location) with their spelling in the file, and whether line 1 is a header."""

    name: str
    columns: tuple[str, ...]
    spelled: tuple[str, ...]
    has_header: bool


def expected_layouts() -> str:
    return "; ".join(f"{k} ({v})" for k, v in LAYOUTS.items())


def _contract_name(header_name: str) -> str:
    return header_name.strip().strip('"').strip().lower()


_FHWA_NAMES = [_contract_name(c) for c in FHWA_HEADER]
_DATAGOV_NAMES = [_contract_name(c) for c in DATAGOV_HEADER]


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def detect_layout(name: str, head: bytes) -> Layout:
    """The layout of a file from its first bytes (a few kB suffice); IngestError for an empty file, a header
    that is not UTF-8, or a layout that is none of the three."""
    if head.startswith(b"\xef\xbb\xbf"):
        head = head[3:]
    first_lines = head.split(b"\n")
    if len(first_lines) > 1:
        first_lines = first_lines[:-1]  # the last piece may be cut mid-line or mid-character
    lines: list[tuple[int, str]] = []
    for number, raw in enumerate(first_lines, start=1):
        if len(lines) == HEAD_LINES:
            break
        try:
            text = raw.decode("utf-8").strip()
        except UnicodeDecodeError as e:
            if not lines:
                raise IngestError(
                    f"{name}: line {number}, byte {e.start + 1}: bytes that are not valid UTF-8 "
                    f"(expected UTF-8 text in one of the layouts: {expected_layouts()})"
                ) from None
            continue
        if text:
            lines.append((number, text))
    if not lines:
        raise IngestError(f"{name}: the file is empty (no data lines); expected one of: {expected_layouts()}")
    number, first = lines[0]
    if "," in first and any(c.isalpha() for c in first.replace("e", "").replace("E", "")):
        spelled = [c.strip().strip('"').strip() for c in first.split(",")]
        names = [c.lower() for c in spelled]
        for layout_name, wanted in (("fhwa-csv", _FHWA_NAMES), ("datagov-csv", _DATAGOV_NAMES)):
            if len(names) == len(wanted) and set(names) == set(wanted):
                return Layout(layout_name, tuple(names), tuple(spelled), has_header=True)
        raise IngestError(
            f"{name}: unknown layout: line {number} is a header of {len(names)} columns "
            f"({', '.join(spelled[:30])}) that matches no known layout; expected one of: {expected_layouts()}"
        )
    counts = [len(t.split()) for _, t in lines if "," not in t and all(_is_number(x) for x in t.split())]
    if counts and max(set(counts), key=counts.count) == len(FHWA_HEADER):
        return Layout("fhwa-txt", tuple(_FHWA_NAMES), tuple(FHWA_HEADER), has_header=False)
    raise IngestError(
        f"{name}: unknown layout: line {number} starts {first[:80]!r} ({len(first.split())} whitespace-separated "
        f"fields, {first.count(',') + 1} comma-separated); expected one of: {expected_layouts()}"
    )


def layout_head(data: bytes) -> bytes:
    """The part of a raw file's content ``data`` that :func:`detect_layout` reads: up to :data:`HEAD_BYTES` past
    its first byte that is not blank (a file may open with more blank lines than that)."""
    first = _NOT_BLANK.search(data)
    return data[: (first.start() if first else len(data)) + HEAD_BYTES]


def read_head(path: Path) -> bytes:
    """:func:`layout_head` of the file ``path``, read in pieces (not the whole file)."""
    with open(path, "rb") as fh:
        head = fh.read(HEAD_BYTES)
        while head and _NOT_BLANK.search(head, len(head) - HEAD_BYTES if len(head) > HEAD_BYTES else 0) is None:
            more = fh.read(HEAD_BYTES)  # blank lines only so far: read on to the first data
            if not more:
                break
            head += more
        head += fh.read(HEAD_BYTES)
    return layout_head(head)


def dataset_for_name(name: str) -> int:
    """The dataset id of an FHWA file from its download name (the .txt name, or the same stem as .csv)."""
    stem = name.rsplit(".", 1)[0] if "." in name else name
    for ds, (_, _, download) in DATASETS.items():
        if stem == download.rsplit(".", 1)[0]:
            return ds
    names = ", ".join(d for _, _, d in DATASETS.values())
    raise IngestError(
        f"{name}: an FHWA-layout file must carry its download name to tell which period it holds; "
        f"expected one of {names} (or the same names ending in .csv)"
    )


PLAUSIBLE_MS = 86_400_000
"""Global_Time values further than a day from every nominal start are left to the parser's bounds check (which
names the line and column), not read as the time a file starts."""


def time_base(head: bytes, layout: Layout) -> tuple[int, int] | None:
    """(line number, time base in ms) of an FHWA-layout file's ``head`` (:func:`layout_head`): the smallest
    ``Global_Time - 100 * Frame_ID`` among its data lines, which is the Global_Time of the period's frame 0 and the
    same on every row of a period, wherever the file is cut (real I-80 4:00: frame 12 at 1113433136100, so
    15:58:54.9 PDT). Lines that do not parse and bases no NGSIM period is near are ignored; None when none is left."""
    at_time, at_frame = layout.columns.index("global_time"), layout.columns.index("frame_id")
    lines = head.split(b"\n")
    if len(lines) > 1:
        lines = lines[:-1]  # the last piece may be cut mid-line
    earliest = None
    header = layout.has_header
    for number, raw in enumerate(lines, start=1):
        text = raw.decode("utf-8", "replace").strip()
        if not text:
            continue
        if header:  # the header line of an FHWA .csv
            header = False
            continue
        fields = text.split(",") if layout.name == "fhwa-csv" else text.split()
        try:
            base = int(float(fields[at_time].strip().strip('"'))) - 100 * int(float(fields[at_frame].strip().strip('"')))
        except (IndexError, ValueError, OverflowError):
            continue
        if min(abs(base - start) for start in NOMINAL_START_MS.values()) > PLAUSIBLE_MS:
            continue
        if earliest is None or base < earliest[1]:
            earliest = (number, base)
    return earliest


def _period(ds: int) -> str:
    loc, period, download = DATASETS[ds]
    return f"{loc} {period} ({download}, from {NOMINAL_START[ds].strftime('%Y-%m-%d %H:%M PDT')})"


def check_period(name: str, head: bytes, layout: Layout) -> int:
    """The dataset an FHWA-layout file ``name`` holds (:func:`dataset_for_name`), checked against its rows' time
    base (:func:`time_base`): IngestError naming the file, the line and the period the rows belong to when the base
    is within ``schemas.headers.MAX_START_DISTANCE_MS`` of another period's start and nearer to it than to the named one's. A
    base far from every period's start (a time base of one's own) is taken by its name, as the ingest always did."""
    ds = dataset_for_name(name)
    first = time_base(head, layout)
    if first is None:
        return ds
    line, ms = first
    nearest = nearest_period(ms)
    if nearest is None or nearest == ds:
        return ds
    at = datetime.fromtimestamp(ms / 1000, PDT).strftime("%Y-%m-%d %H:%M:%S PDT")
    raise IngestError(
        f"{name}: line {line}, columns Global_Time and Frame_ID: its rows' period starts at {at} (Global_Time - "
        f"100 * Frame_ID = {ms}), the start of {_period(nearest)}: the file is that period's, under another name; "
        f"its name says {_period(ds)}, so its rows would be published as that dataset: rename it to "
        f"{DATASETS[nearest][2]}"
    )


def raw_layouts(files: list[Path]) -> dict[Path, Layout]:
    """The layout of each raw file (:func:`read_head`, :func:`detect_layout`); IngestError naming the first file
    that is unreadable, empty or in none of the known layouts, or an FHWA-layout file whose name is not the
    download name of the period its rows hold (:func:`check_period`): a folder of other files, or of misnamed
    ones, fails here, before anything starts."""
    layouts = {}
    for path in files:
        try:
            head = read_head(path)
        except OSError as exc:
            raise IngestError(f"{path}: cannot be read ({exc.strerror or exc})") from None
        if not head.strip():
            raise IngestError(f"{path.name}: the file is empty ({len(head):,} bytes, blank or none); expected NGSIM "
                              "trajectory rows")
        layouts[path] = detect_layout(path.name, head)
        if layouts[path].name != "datagov-csv":
            check_period(path.name, head, layouts[path])
    return layouts
