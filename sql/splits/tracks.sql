-- splits.tracks (a view, for SQL inspection): every staged row with its vehicle's split, the rows the published
-- tracks.parquet files hold (schemas/splits.py TRACK_COLUMNS), plus the row's first raw line_number.
-- Feet and frames of 0.1 s.

select
    v.split, s.dataset_id, s.vehicle_id, s.frame_id, s.local_x, s.local_y, s.line_number
from staging.trajectories as s
join splits.vehicles as v using (dataset_id, vehicle_id)
