-- The latest finished run of each model, with recorded_rmse_m: the last-step RMSE (m) of the run's first
-- evaluation on test (NULL before one).
with latest as (
    select * exclude (config) from runs where status = 'finished'
    qualify row_number() over (partition by model order by created_utc desc, run_id desc) = 1
), first_eval as (
    select run_id, arg_min(eval_id, evaluated_utc) as eval_id from results where split = 'test' group by run_id
), recorded as (
    select r.run_id, arg_max(r.rmse_m, r.step) as recorded_rmse_m
    from results r join first_eval using (run_id, eval_id) group by r.run_id
)
select latest.*, recorded.recorded_rmse_m from latest left join recorded using (run_id) order by model
