-- The base tables of the connection's database (schema, table), in name order.
select schema_name, table_name from duckdb_tables()
where database_name = current_database() and not internal
order by all
