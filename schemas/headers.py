"""The raw layouts' names and headers: what a raw NGSIM file may look like (standard library only, so that
`ngsim etl` recognises the files before it starts anything, pipelines.rawfolder). schemas.raw re-exports them.
"""

from __future__ import annotations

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
