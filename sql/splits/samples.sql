-- splits.samples (a view): every eligible row with the 47 columns of the reference traj matrix (spec 2.7):
-- dataset, vehicle, frame, Local_X, Local_Y (ft), lane, lateral and longitudinal labels, the 39 grid ids.
-- Reference: preprocess_data.m L206-238, traj(:, 1:47) of the rows kept. Each published split is this view
-- filtered to the split, in the reference's order: dataset id, then raw-file order (line_number).

with sample_rows as (
    select split, dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id, line_number
    from splits.sample_rows
),

labelled as (
    select r.*, m."lateral", m.longitudinal
    from sample_rows as r
    join features.maneuvers as m using (dataset_id, line_number)
),

gridded as (
    select l.*, g.* exclude (dataset_id, vehicle_id, frame_id, line_number)
    from labelled as l
    join features.neighbour_grid as g using (dataset_id, line_number)
)

select
    split, dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id, "lateral", longitudinal,
    columns('^grid_\d\d$'),
    line_number
from gridded
