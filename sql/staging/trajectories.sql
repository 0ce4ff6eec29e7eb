-- staging.trajectories: the reference's six columns of every distinct raw row, per vehicle in frame order.
-- Units: feet (local_x lateral, local_y longitudinal), frames of 0.1 s.
-- Reference: preprocess_data.m L32-52 (spec 2.1): [dsId, vehId, frame, Local_X, Local_Y, Lane_ID] cast to
-- single; US-101 (datasets 1-3) lanes >= 6 capped to 6, I-80 not capped.
-- Deviation (documented): exact duplicate raw rows (all source columns equal within a dataset) collapse to one;
-- the reference keeps both copies. line_number / last_line_number keep the first and last physical line of the
-- copies, so both "file order" and "the copy the reference visits last" stay known.
-- File order is the order of the FHWA file, the one the reference visits (it decides which of two vehicles in one
-- grid cell is kept): for an FHWA file its physical line; for the data.transportation.gov combined CSV, which is
-- unsorted (SOURCES.md), the line the row has in the FHWA file of its period, i.e. its rank by (Vehicle_ID,
-- Frame_ID), CSV line breaking ties. So the CSV gives the FHWA files' grid whatever its own row order.

with combined_csv_files as (
    select source_file from raw.ingest_log where layout = 'datagov-csv'
),

raw_rows as (
    select dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id, line_number, line_number as source_line
    from raw.trajectories
    anti join combined_csv_files using (source_file)
    union all
    select
        dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id,
        row_number() over (partition by dataset_id order by vehicle_id, frame_id, line_number) as line_number,
        line_number as source_line
    from raw.trajectories
    semi join combined_csv_files using (source_file)
),

positioned_raw as materialized (
    -- the one full sort: every raw row's position in its vehicle's (frame, line) order, its vehicle's row count,
    -- and whether another row of its vehicle has its frame (only such rows can be exact duplicates, and they
    -- are rare, so every source column is compared on them alone)
    select
        *,
        row_number() over vehicle_lines - 1 as raw_pos,
        count(*) over (partition by dataset_id, vehicle_id) as raw_vehicle_rows,
        coalesce(lag(frame_id) over vehicle_lines = frame_id, false)
            or coalesce(lead(frame_id) over vehicle_lines = frame_id, false) as shares_frame
    from raw_rows
    window vehicle_lines as (partition by dataset_id, vehicle_id order by frame_id, line_number)
),

shared_frame_vehicles as (
    select distinct dataset_id, vehicle_id from positioned_raw where shares_frame
),

clean_rows as (
    -- vehicles with one row per frame: nothing collapses, so the raw positions are the staged ones
    select
        dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id,
        line_number,
        line_number as last_line_number,
        1 as copies,
        raw_pos as row_pos,
        raw_vehicle_rows as vehicle_rows
    from positioned_raw
    anti join shared_frame_vehicles using (dataset_id, vehicle_id)
),

shared_frame_rows as (
    select * from positioned_raw semi join shared_frame_vehicles using (dataset_id, vehicle_id)
),

single_rows as (
    select
        dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id,
        line_number,
        line_number as last_line_number,
        1 as copies
    from shared_frame_rows
    where not shares_frame
),

collapsed_rows as (
    select
        r.dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id,
        min(file_line) as line_number,
        max(file_line) as last_line_number,
        count(*) as copies
    from raw.trajectories as r
    join (select dataset_id, source_line, line_number as file_line from shared_frame_rows where shares_frame) as n
        on r.dataset_id = n.dataset_id and r.line_number = n.source_line
    -- every source column: only rows equal in all of them are duplicates
    group by
        r.dataset_id, vehicle_id, frame_id, total_frames, global_time, local_x, local_y, global_x, global_y,
        v_length, v_width, v_class, v_vel, v_acc, lane_id, o_zone, d_zone, int_id, section_id, direction,
        movement, preceding, following, space_headway, time_headway
),

repositioned_rows as (
    -- the vehicles with a repeated frame: positions counted again over their distinct rows
    select
        *,
        row_number() over vehicle_order - 1 as row_pos,
        count(*) over (partition by dataset_id, vehicle_id) as vehicle_rows
    from (select * from single_rows union all select * from collapsed_rows)
    window vehicle_order as (partition by dataset_id, vehicle_id order by frame_id, line_number)
),

distinct_rows as (
    select * from clean_rows
    union all
    select * from repositioned_rows
),

reference_columns as (
    select
        dataset_id::TINYINT as dataset_id,
        vehicle_id::INTEGER as vehicle_id,
        frame_id::INTEGER as frame_id,
        local_x::FLOAT as local_x,
        local_y::FLOAT as local_y,
        case when dataset_id <= 3 and lane_id >= 6 then 6 else lane_id end::TINYINT as lane_id,
        lane_id::TINYINT as raw_lane_id,
        line_number::INTEGER as line_number,
        last_line_number::INTEGER as last_line_number,
        copies::INTEGER as copies,
        row_pos::INTEGER as row_pos,
        vehicle_rows::INTEGER as vehicle_rows
    from distinct_rows
)

select
    dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id, raw_lane_id,
    line_number, last_line_number, copies, row_pos, vehicle_rows
from reference_columns
order by dataset_id, vehicle_id, frame_id, line_number
