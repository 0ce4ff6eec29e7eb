-- The sample rows of split $split: the count the published samples.parquet must have.
select count(*) from splits.sample_rows where split = $split
