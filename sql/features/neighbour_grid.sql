-- features.neighbour_grid: the 3 x 13 neighbour grid of every staged row (pipelines/stages/s3_features_neighbour_grid.py
-- computes it, schemas/features.py NeighbourGrid guards it). Rows keyed by (dataset_id, line_number), in staging order.
-- grid_NN = lane * 13 + cell (lane 0 left, 1 same, 2 right; cell 0 = 90 ft behind .. 12 = 90 ft ahead, 15 ft each):
-- the neighbour's vehicle id, 0 = empty.
-- The grid columns are mostly 0: DuckDB chose run-length encoding for every one of their segments at full scale,
-- and naming it here spares it the analysis of the other methods (grid insert 6.0 -> 4.0 cpu-s at 10 M rows,
-- same file size).

create schema if not exists features;

create table features.neighbour_grid (
    dataset_id  tinyint,
    vehicle_id  integer,
    frame_id    integer,
    line_number integer,
    grid_00     integer using compression rle,
    grid_01     integer using compression rle,
    grid_02     integer using compression rle,
    grid_03     integer using compression rle,
    grid_04     integer using compression rle,
    grid_05     integer using compression rle,
    grid_06     integer using compression rle,
    grid_07     integer using compression rle,
    grid_08     integer using compression rle,
    grid_09     integer using compression rle,
    grid_10     integer using compression rle,
    grid_11     integer using compression rle,
    grid_12     integer using compression rle,
    grid_13     integer using compression rle,
    grid_14     integer using compression rle,
    grid_15     integer using compression rle,
    grid_16     integer using compression rle,
    grid_17     integer using compression rle,
    grid_18     integer using compression rle,
    grid_19     integer using compression rle,
    grid_20     integer using compression rle,
    grid_21     integer using compression rle,
    grid_22     integer using compression rle,
    grid_23     integer using compression rle,
    grid_24     integer using compression rle,
    grid_25     integer using compression rle,
    grid_26     integer using compression rle,
    grid_27     integer using compression rle,
    grid_28     integer using compression rle,
    grid_29     integer using compression rle,
    grid_30     integer using compression rle,
    grid_31     integer using compression rle,
    grid_32     integer using compression rle,
    grid_33     integer using compression rle,
    grid_34     integer using compression rle,
    grid_35     integer using compression rle,
    grid_36     integer using compression rle,
    grid_37     integer using compression rle,
    grid_38     integer using compression rle
);
