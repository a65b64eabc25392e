# @package _global_
# Issue 23's default, pinned so every later default is paired against it: the place memory
# (every feature of the place, k 1, the selected place, the scaled descriptors' own distance, no
# self-normalisation, no geometry) with the nuisance stage's soft rule at weight 0.5.
#   placechange experiment=memory_soft                   # ~2-4 min on 2 cores, cold cache
#   placechange -m experiment=memory_soft dataset.city_seed=0,1,2,3,4
anomaly: {scorer: memory, coreset: 1.0, k: 1, scope: place, projection: none, normalise: none,
          geometry: none}
nuisance: {enabled: true, tn: 30.0, drop: soft, weight: 0.5, matcher: ratio, positives: unmatched}
head: {size: 0, rest_weight: 0.0}  # the rule's own order (no head re-ordering, no blend past it)
experiment:
  name: memory_soft
