-- One training run by id ($run_id).
select * from runs where run_id = $run_id
