defaults:  # a real walk: the nuisance stage off unless asked for (nuisance=on; docs/results.md, "Real walks")
  - override /nuisance@_global_.nuisance: "off"

# A real walk with objects pasted into its revisit (experiments/make_gardenspoint.py writes it):
#   python -m experiments.make_gardenspoint --gardenspoint PATH --tsunami PATH --out DIR
#   placechange dataset=gardenspoint dataset.root=DIR/val      (settings are chosen here)
#   placechange dataset=gardenspoint dataset.root=DIR/report   (and reported here)
# The folder reader: the map traversal is split=map, the revisit split=query, frame i of one at
# the place of frame i of the other (x = 2 m x frame index; no poses), so each query's
# reference is its own index. About 50 pasted queries per half (all evaluated: n_queries 109).
# The experience is read only where nuisance.positives takes positives from it (e.g. point it
# at the third traversal, night_right).
name: folder
root: ???
experience: null
min_travel_m: 400.0  # unused: the split names the queries
max_ref_dist_m: 10.0
n_queries: 109
query_seed: 0
