-- 1 when the database $db (eval.duckdb's catalog) has the eval schema, else 0.
select count(*) from information_schema.schemata where catalog_name = $db and schema_name = 'eval'
