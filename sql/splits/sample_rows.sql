-- splits.sample_rows: the eligible rows of every split: which (dataset, vehicle, frame) rows are samples.
-- Reference: preprocess_data.m L206-238 (spec 2.6): keep (k, id, t) iff tracks{k,id}(1,31) <= t and
-- tracks{k,id}(1,end) > t + 1, the track being the vehicle's rows of its own split. The protocol sets
-- $min_future_frames (reference: 2, i.e. last frame >= t + 2); $history_rows (31) chose frame_31 in
-- splits.vehicles. Unordered: splits.samples (sql/splits/samples.sql) adds the reference columns and the order.

with staged as (
    select dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id, line_number
    from staging.trajectories
),

vehicles as (
    select dataset_id, vehicle_id, split, frame_31, last_frame
    from splits.vehicles
),

eligible as (
    select v.split, s.*
    from staged as s
    join vehicles as v using (dataset_id, vehicle_id)
    where v.frame_31 is not null
      and v.frame_31 <= s.frame_id
      and v.last_frame >= s.frame_id + $min_future_frames
)

select split, dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id, line_number
from eligible
