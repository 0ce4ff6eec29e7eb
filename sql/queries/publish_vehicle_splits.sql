-- Every vehicle's split: which split files its samples and tracks go to.
select dataset_id, vehicle_id, split from splits.vehicles
