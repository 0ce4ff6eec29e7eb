-- What meta.step_keys records for ETL step $step: its key, the tables it wrote (JSON list), its reports (JSON).
select key, tables, reports from meta.step_keys where step = $step
