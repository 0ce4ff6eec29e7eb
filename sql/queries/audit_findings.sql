-- Suspicious raw data (pipelines/audit.py), all four kinds in two sorts of raw.trajectories: one row per kind
-- found: (kind, count, the first $examples findings as 'file:line' in (file, line) order).
-- A finding's line is the first row of its (dataset, vehicle, frame) key for 'conflict', else its own row.
-- The sorts carry integers only: a finding is (dataset, line) until the end, where its dataset names its file
-- (each dataset comes from one file, pipelines/ingest.py); a file name in the sorts cost 40 % more.
-- Feet and frames of 0.1 s; $reuse_gap frames (10 s) split a vehicle id's track into two vehicles.

with tracks as materialized (
    -- one sort by (dataset, vehicle, frame) gives the frame steps and the keys on several rows
    select
        line_number, dataset_id, vehicle_id, frame_id,
        frame_id - lag(frame_id) over track as step,
        coalesce(lag(frame_id) over track = frame_id, false)
            or coalesce(lead(frame_id) over track = frame_id, false) as shares_key
    from raw.trajectories
    window track as (partition by dataset_id, vehicle_id order by frame_id)
),

repeated_keys as (
    select distinct dataset_id, vehicle_id, frame_id from tracks where shares_key
),

conflicting as (
    -- two or more rows on one key that differ in some source column (exact duplicates: staging's business)
    select 'conflict' as kind, dataset_id, min(line_number) as line_number
    from raw.trajectories
    join repeated_keys using (dataset_id, vehicle_id, frame_id)
    group by dataset_id, vehicle_id, frame_id
    having count(distinct hash(total_frames, global_time, local_x, local_y, global_x, global_y, v_length, v_width,
                               v_class, v_vel, v_acc, lane_id, preceding, following, space_headway,
                               time_headway)) > 1
),

stepped as (
    select case when step > $reuse_gap then 'reuse' else 'gap' end as kind, dataset_id, line_number
    from tracks
    where step > 1
),

ahead as (
    -- the second sort, by (dataset, frame, lane, Local_Y): the next vehicle ahead in the same lane
    select
        dataset_id, line_number, vehicle_id, local_y,
        lead(vehicle_id) over lane_order as next_id,
        lead(local_y) over lane_order - lead(v_length) over lane_order as next_rear
    from raw.trajectories
    window lane_order as (partition by dataset_id, frame_id, lane_id order by local_y, vehicle_id)
),

overlapping as (
    select 'overlap' as kind, dataset_id, line_number
    from ahead
    where next_id is not null and next_id <> vehicle_id and local_y > next_rear
),

dataset_files as (
    select distinct dataset_id, source_file from raw.trajectories
),

findings as (
    select * from conflicting
    union all
    select * from stepped
    union all
    select * from overlapping
)

select kind, count(*), min_by(source_file || ':' || line_number, (source_file, line_number), $examples)
from findings
join dataset_files using (dataset_id)
group by kind
