-- The 39 neighbour-grid ids of every staged row of dataset $dataset, by line (the publisher picks the sample
-- rows').
select line_number, columns('^grid_\d\d$') from features.neighbour_grid where dataset_id = $dataset
