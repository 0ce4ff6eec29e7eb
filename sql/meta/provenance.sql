-- meta.provenance: one row, the manifest's provenance block as JSON (the raw files by name, sha256 and size,
-- and whether the simulator's sidecar vouches for them), written by pipelines/integrity.py record_provenance
-- after ingestion and read by the publish step into the manifest.

create schema if not exists meta;

create or replace table meta.provenance (
    provenance varchar
);
