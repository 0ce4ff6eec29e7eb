-- The tables of the eval schema of the connection's database.
select table_name from information_schema.tables where table_schema = 'eval' and table_catalog = current_database()
