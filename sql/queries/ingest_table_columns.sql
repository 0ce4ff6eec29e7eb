-- The columns of table $schema.$table (name, type), in column order: the raw tables' contract check.
select column_name, data_type from information_schema.columns
where table_schema = $schema and table_name = $table
order by ordinal_position
