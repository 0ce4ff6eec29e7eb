-- The rows of the latest evaluation of every run on split $split (one row per step).
with latest as (
    select run_id, arg_max(eval_id, evaluated_utc) as eval_id from results where split = $split group by run_id
)
select r.* from results r join latest using (run_id, eval_id) order by r.model, r.run_id, r.step
