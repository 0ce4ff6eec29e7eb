-- raw.trajectories: one row per freeway data line of every ingested NGSIM file, all source columns typed,
-- with its provenance. NGSIM units: feet, ft/s, ft/s², frames of 0.1 s, Global_Time in ms since 1970.
-- Key (source_file, line_number); exact duplicate rows are kept (staging removes them).
-- Written by pipelines/ingest.py; guarded by schemas/raw.py RawTrajectory, whose RAW_COLUMNS must list
-- these columns in this order and these types (tests/ingest/test_schemas.py checks it).
-- Each column's compression is the one DuckDB chooses for it at full scale anyway (pragma storage_info: ALP for
-- the measured doubles, RLE for ids, classes, lanes and sizes, bit-packing for frames, times and lines; the
-- constant and all-NULL columns and the file names left to DuckDB); naming it spares the analysis of the other
-- methods (the raw insert of the 10 M parsed full-scale rows: 10.2-10.4 -> 9.1-9.7 cpu-s, interleaved A/B runs
-- under nice 19 at load 15-17, commit 06bd94e; same content). A segment whose values are all one is still stored as
-- a constant.

create schema if not exists raw;

create table raw.trajectories (
    dataset_id    tinyint,  -- 1..6, reference order
    location      varchar,  -- 'us-101' | 'i-80'
    period        varchar,  -- e.g. '0750am-0805am', '0400-0415'
    source_file   varchar,  -- file name as found in the raw folder
    line_number   integer using compression bitpacking,  -- 1-based physical line in source_file (header = line 1 for CSV)
    vehicle_id    integer using compression rle,
    frame_id      integer using compression bitpacking,
    total_frames  integer using compression rle,
    global_time   bigint using compression bitpacking,  -- ms since epoch
    local_x       double using compression alp,  -- ft, lateral, front centre from the left edge of the section
    local_y       double using compression alp,  -- ft, longitudinal, front centre from the entry edge
    global_x      double using compression alp,  -- ft, CA State Plane
    global_y      double using compression alp,
    v_length      double using compression rle,  -- ft
    v_width       double using compression rle,  -- ft
    v_class       tinyint using compression rle,  -- 1 motorcycle, 2 auto, 3 truck
    v_vel         double using compression alp,  -- ft/s
    v_acc         double using compression alp,  -- ft/s²
    lane_id       tinyint using compression rle,
    o_zone        smallint, -- o_zone .. movement: only in the combined CSV; NULL on freeway rows and in FHWA files
    d_zone        smallint,
    int_id        smallint,
    section_id    smallint,
    direction     smallint,
    movement      smallint,
    preceding     integer using compression rle,  -- vehicle id, 0 = none
    following     integer using compression rle,  -- vehicle id, 0 = none
    space_headway double using compression alp,  -- ft, front to front
    time_headway  double using compression alp  -- s, 9999.99 when own speed is 0
);
