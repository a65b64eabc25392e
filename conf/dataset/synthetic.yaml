# The embedded procedural city (generated on first use under paths.data_dir). size: tiny | default | malaga
name: synthetic
size: default
city_seed: 0
experience_seed: null  # null: city_seed + 100
min_travel_m: 400.0
max_ref_dist_m: 10.0
n_queries: 109
query_seed: 0
