defaults:  # a real walk: the nuisance stage off unless asked for (nuisance=on; docs/results.md, "Real walks")
  - override /nuisance@_global_.nuisance: "off"

# A Malaga Urban Dataset extract as published: dataset.root=.../malaga-urban-dataset-extract-10
# dataset.experience=<another extract or folder, where nuisance.positives reads it>  dataset.changes=<changes.csv, default ROOT/changes.csv>
name: malaga
root: ???
experience: null
changes: null
min_travel_m: 400.0
max_ref_dist_m: 10.0
n_queries: 109
query_seed: 0
camera: left
