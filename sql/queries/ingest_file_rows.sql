-- The rows raw.trajectories holds from raw file $file.
select count(*) from raw.trajectories where source_file = $file
