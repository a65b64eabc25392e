# The PCD layout (TSUNAMI / GSV: ROOT/t0/*.jpg, t1/*.jpg, mask/*.png): dataset=pcd dataset.root=PATH
# Pair k's map: `crops` crops of t0 `crop_width` wide; t1 its query, the mask its ground truth.
# dataset.pairs='0:50' picks a subset (e.g. a validation split). The visual experience is the
# synthetic experience city of `size` / `experience_seed` unless dataset.experience=PATH.
name: pcd
root: ???
experience: null
crops: 10
crop_width: 0.3
pairs: null
size: default
experience_seed: null  # null: city_seed + 100
min_travel_m: 400.0
max_ref_dist_m: 10.0
n_queries: 109
query_seed: 0
