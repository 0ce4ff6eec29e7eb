-- The provenance record (JSON) the ETL wrote after ingestion (sql/meta/provenance.sql).
select provenance from meta.provenance
