-- Datasets of raw.trajectories that come from more than one raw file, with those files' names (staging
-- expects one file per dataset: its line_number is the file order).
select dataset_id, string_agg(distinct source_file, ', ') from raw.trajectories
group by dataset_id having count(distinct source_file) > 1
