-- splits.vehicles: one row per (dataset, vehicle) with its split and the frames that decide its eligibility.
-- Reference: preprocess_data.m L157-173 (spec 2.4). Per dataset ul1 = round(0.7 * max id), ul2 = round(0.8 * max
-- id); train id <= ul1 < val id <= ul2 < test id. The ids are single in the reference (traj is cast to single)
-- and MATLAB evaluates single * double in single, so the products are float32; round is half away from zero.
-- A vehicle's track is its staged rows in frame order (spec 2.5): frame_31 is the frame of its 31st row
-- (NULL under 31 rows), last_frame the frame of its last row.

with tracks as (
    select dataset_id, vehicle_id, frame_id, row_pos, vehicle_rows
    from staging.trajectories
),

vehicles as (
    select
        dataset_id,
        vehicle_id,
        count(*)::INTEGER as track_rows,
        min(frame_id)::INTEGER as first_frame,
        max(frame_id) filter (where row_pos = $history_rows - 1)::INTEGER as frame_31,
        max(frame_id)::INTEGER as last_frame
    from tracks
    group by dataset_id, vehicle_id
),

thresholds as (
    select
        dataset_id,
        max(vehicle_id)::INTEGER as max_vehicle_id,
        floor((0.7::FLOAT * max(vehicle_id)::FLOAT)::DOUBLE + 0.5)::INTEGER as train_max_id,
        floor((0.8::FLOAT * max(vehicle_id)::FLOAT)::DOUBLE + 0.5)::INTEGER as val_max_id
    from vehicles
    group by dataset_id
)

select
    v.dataset_id,
    v.vehicle_id,
    case
        when v.vehicle_id <= t.train_max_id then 'train'
        when v.vehicle_id <= t.val_max_id then 'val'
        else 'test'
    end as split,
    v.track_rows,
    v.first_frame,
    v.frame_31,
    v.last_frame,
    t.max_vehicle_id,
    t.train_max_id,
    t.val_max_id
from vehicles as v
join thresholds as t using (dataset_id)
order by v.dataset_id, v.vehicle_id
