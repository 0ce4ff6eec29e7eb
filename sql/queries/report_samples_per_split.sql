-- Sample rows of splits.sample_rows per split and dataset (the samples stage's report).
select split, dataset_id, count(*) from splits.sample_rows group by all order by all
