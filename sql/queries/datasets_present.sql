-- Rows of raw.trajectories per dataset id (1..6, schemas/raw.py DATASETS).
select dataset_id, count(*) from raw.trajectories group by all order by all
