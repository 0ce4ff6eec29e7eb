-- The kind of table $schema.$name ('BASE TABLE', 'VIEW', ...); no row when there is none.
select table_type from information_schema.tables where table_schema = $schema and table_name = $name
