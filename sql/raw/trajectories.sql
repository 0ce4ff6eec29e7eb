-- raw.trajectories: one row per freeway data line of every ingested NGSIM file, all source columns typed,
-- with its provenance. NGSIM units: feet, ft/s, ft/s², frames of 0.1 s, Global_Time in ms since 1970.
-- Key (source_file, line_number); exact duplicate rows are kept (staging removes them).
-- Written by pipelines/ingest.py; guarded by schemas/raw.py RawTrajectory, whose RAW_COLUMNS must list
-- these columns in this order and these types (tests/ingest/test_schemas.py checks it).

create schema if not exists raw;

create table raw.trajectories (
    dataset_id    tinyint,  -- 1..6, reference order
    location      varchar,  -- 'us-101' | 'i-80'
    period        varchar,  -- e.g. '0750am-0805am', '0400-0415'
    source_file   varchar,  -- file name as found in the raw folder
    line_number   integer,  -- 1-based physical line in source_file (header = line 1 for CSV)
    vehicle_id    integer,
    frame_id      integer,
    total_frames  integer,
    global_time   bigint,   -- ms since epoch
    local_x       double,   -- ft, lateral, front centre from the left edge of the section
    local_y       double,   -- ft, longitudinal, front centre from the entry edge
    global_x      double,   -- ft, CA State Plane
    global_y      double,
    v_length      double,   -- ft
    v_width       double,   -- ft
    v_class       tinyint,  -- 1 motorcycle, 2 auto, 3 truck
    v_vel         double,   -- ft/s
    v_acc         double,   -- ft/s²
    lane_id       tinyint,
    o_zone        smallint, -- o_zone .. movement: only in the combined CSV; NULL on freeway rows and in FHWA files
    d_zone        smallint,
    int_id        smallint,
    section_id    smallint,
    direction     smallint,
    movement      smallint,
    preceding     integer,  -- vehicle id, 0 = none
    following     integer,  -- vehicle id, 0 = none
    space_headway double,   -- ft, front to front
    time_headway  double    -- s, 9999.99 when own speed is 0
);
