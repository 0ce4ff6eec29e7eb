-- Every training run, oldest first (its config JSON left out).
select * exclude (config) from runs order by created_utc
