-- Rows of raw.trajectories per raw file.
select source_file, count(*) from raw.trajectories group by all
