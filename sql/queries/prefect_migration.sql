-- The Alembic revision a Prefect server's SQLite database is migrated to (SQLite, not DuckDB: Prefect's own
-- database; pipelines/orchestration/launch.py checks a database template with it).
select version_num from alembic_version
