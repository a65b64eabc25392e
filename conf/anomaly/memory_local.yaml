# The default change scorer (issue 30; docs/design.md §7): the place memory, a query feature's
# distance to the nearest of its place's own map features, divided by how novel the map showed
# itself *where the feature stands* in the image: the memory rows' self-novelty (each row's
# distance to the place's rows from other frames) smoothed over the image by a Gaussian of
# `sigma` px, to the power `alpha`. Foliage lands where the map's own rows were foliage; a new
# object where the map showed a steady wall. sigma 64 and alpha 0.5 were chosen on the validation
# cities 100-104, TSUNAMI pairs 0-49 and the Gardens Point walk's frames 0-99 (docs/results.md).
#   placechange anomaly=memory_local anomaly.sigma=96      # anomaly=memory: issue 23's plain distance
scorer: memory
coreset: 1.0
k: 1
scope: place
projection: none  # none | learned (a metric trained on the map's successive-frame matches)
projection_dim: 32
projection_steps: 500
normalise: local  # none | lof | ratio | diff | local | both (against the place's own novelty)
gap: 1  # frames between a memory row and the rows its self-novelty is measured on
eps: 0.05  # local: distance / (local self-novelty + eps) ** alpha
alpha: 0.5
sigma: 64.0  # px, the Gaussian over the memory rows' keypoints
novelty_rows: 1024  # rows per place whose self-novelty is measured (a seeded draw; null: all)
geometry: none  # none | homography | fundamental (seen here, not only seen)
radius: 24.0  # px: how near the model must map a map row to the feature
geometry_weight: 1.0  # plain + w x (placed - plain)
mining: other_places  # unused by the memory
ratio: 1.0
seed: ${seed}
