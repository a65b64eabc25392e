defaults:  # a real walk: the nuisance stage off unless asked for (nuisance=on; docs/results.md, "Real walks")
  - override /nuisance@_global_.nuisance: "off"

# Any dataset in the folder layout (docs/design.md §5): dataset.root=PATH dataset.experience=PATH
# (the experience is read only where nuisance.positives takes positives from it)
name: folder
root: ???
experience: null
min_travel_m: 400.0
max_ref_dist_m: 10.0
n_queries: 109
query_seed: 0
