-- The tables and views of the attached database $db (schema, name): what `ngsim sql` exposes under its own name.
select schema_name, table_name from duckdb_tables() where database_name = $db
union all
select schema_name, view_name from duckdb_views() where not internal and database_name = $db
