-- The columns of table $schema.$table of the connection's database (name, type), in column order: the raw
-- tables' contract check, the manifest's table checksums and the comments.
select column_name, data_type from duckdb_columns()
where database_name = current_database() and schema_name = $schema and table_name = $table
order by column_index
