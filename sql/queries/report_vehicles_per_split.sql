-- Vehicles of splits.vehicles per split (the split stage's report).
select split, count(*) from splits.vehicles group by split
