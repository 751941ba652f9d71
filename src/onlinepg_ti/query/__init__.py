"""Open-vocabulary queries on a saved run (paper §3.3, last step): text -> relevant voxels and instances."""
