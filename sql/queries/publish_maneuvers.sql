-- The maneuver labels of every staged row of dataset $dataset, by line (the publisher picks the sample rows').
select line_number, "lateral", longitudinal from features.maneuvers where dataset_id = $dataset
