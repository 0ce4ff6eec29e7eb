-- Every raw file the raw tables know of, logged or with rows, by name.
select source_file from raw.ingest_log
union
select distinct source_file from raw.trajectories
order by 1
