"""The raw layouts' names and headers, and the six datasets with their download names and nominal starts: what
a raw NGSIM file may look like and which period it must hold (standard library only, so that `ngsim etl`
recognises the files before it starts anything, pipelines.rawfolder). schemas.raw re-exports them.
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime, timedelta, timezone

# The 18 FHWA columns in file order (SOURCES.md); names in the FHWA .csv header spelling.
FHWA_HEADER = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
    "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding", "Following",
    "Space_Headway", "Time_Headway",
]
# The 25 columns of the data.transportation.gov combined CSV, in its order and spelling.
DATAGOV_HEADER = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X", "Global_Y",
    "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "O_Zone", "D_Zone", "Int_ID", "Section_ID",
    "Direction", "Movement", "Preceding", "Following", "Space_Headway", "Time_Headway", "Location",
]

LAYOUTS: dict[str, str] = {
    "fhwa-txt": "FHWA .txt: 18 whitespace-separated numeric fields per line, no header",
    "fhwa-csv": "FHWA .csv: comma-separated, header of the 18 FHWA names (Vehicle_ID ... Time_Headway)",
    "datagov-csv": "data.transportation.gov combined CSV: header of 25 names (Vehicle_ID ... Time_Headway, Location)",
}
"""The raw layouts ingestion reads, by the name used in raw.ingest_log.layout and in error messages."""

# (location, period, download file name) by dataset_id, the reference order.
DATASETS: dict[int, tuple[str, str, str]] = {
    1: ("us-101", "0750am-0805am", "trajectories-0750am-0805am.txt"),
    2: ("us-101", "0805am-0820am", "trajectories-0805am-0820am.txt"),
    3: ("us-101", "0820am-0835am", "trajectories-0820am-0835am.txt"),
    4: ("i-80", "0400-0415", "trajectories-0400-0415.txt"),
    5: ("i-80", "0500-0515", "trajectories-0500-0515.txt"),
    6: ("i-80", "0515-0530", "trajectories-0515-0530.txt"),
}

PDT = timezone(timedelta(hours=-7))
NOMINAL_START: dict[int, datetime] = {
    1: datetime(2005, 6, 15, 7, 50, tzinfo=PDT),
    2: datetime(2005, 6, 15, 8, 5, tzinfo=PDT),
    3: datetime(2005, 6, 15, 8, 20, tzinfo=PDT),
    4: datetime(2005, 4, 13, 16, 0, tzinfo=PDT),
    5: datetime(2005, 4, 13, 17, 0, tzinfo=PDT),
    6: datetime(2005, 4, 13, 17, 15, tzinfo=PDT),
}
"""Nominal start of each dataset's 15 minutes (data.transportation.gov file names; PDT = UTC-7)."""
NOMINAL_START_MS = {k: int(v.timestamp() * 1000) for k, v in NOMINAL_START.items()}
MAX_START_DISTANCE_MS = 10 * 60_000
"""A period must start within this of its nominal start (the real ones start 20-70 s off): a period of the
combined CSV (pipelines.ingest); an FHWA file's time base is refused as misnamed only within this of another period's
start (pipelines.rawfolder)."""


def nearest_period(ms: int, candidates: Iterable[int] = DATASETS) -> int | None:
    """The dataset among ``candidates`` whose nominal start is nearest to ``ms`` (Global_Time, ms since 1970),
    or None when even that one starts more than :data:`MAX_START_DISTANCE_MS` away."""
    ds = min(candidates, key=lambda d: abs(ms - NOMINAL_START_MS[d]))
    return ds if abs(ms - NOMINAL_START_MS[ds]) <= MAX_START_DISTANCE_MS else None
