-- The tables and views of the connection's database: (kind 'TABLE' | 'VIEW', schema, name), in name order.
select 'TABLE', schema_name, table_name from duckdb_tables()
where database_name = current_database() and not internal
union all
select 'VIEW', schema_name, view_name from duckdb_views()
where database_name = current_database() and not internal
order by 2, 3
