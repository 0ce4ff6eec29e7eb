-- The raw files ingested (name, sha256, bytes), by name: the manifest's provenance lists them.
select source_file, sha256, size_bytes from raw.ingest_log order by 1
