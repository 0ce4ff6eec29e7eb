-- The sample rows of dataset $dataset (splits.sample_rows), as stored: the publisher sorts them by line.
select * from splits.sample_rows where dataset_id = $dataset
