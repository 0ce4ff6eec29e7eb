-- The datasets (comma-separated ids) each logged raw file holds.
select source_file, dataset_ids from raw.ingest_log
