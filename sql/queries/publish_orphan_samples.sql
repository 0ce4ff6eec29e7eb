-- Up to 5 vehicles of the split file $samples that its vehicles file $vehicles lacks (none when they agree).
select distinct s.dataset_id, s.vehicle_id from read_parquet($samples) as s
anti join read_parquet($vehicles) as v using (dataset_id, vehicle_id) limit 5
