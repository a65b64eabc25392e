# The place memory's plain distance (issue 23's default; docs/design.md §7): a query feature's
# change score is its distance to the nearest of its place's own map features (or of a k-centre
# coreset of them); nothing is trained. The default scorer is anomaly=memory_local.
#   placechange anomaly=memory [anomaly.coreset=0.25] [anomaly.k=3] [anomaly.scope=neighbours]
scorer: memory
coreset: 1.0
k: 1
scope: place
projection: none  # none | learned (a metric trained on the map's successive-frame matches)
projection_dim: 32
projection_steps: 500
normalise: none  # none | lof | ratio | diff | local (against the place's own novelty)
gap: 1  # frames between a memory row and the rows its self-novelty is measured on
eps: 0.05  # ratio: distance / (self-novelty + eps) ** alpha
alpha: 1.0
sigma: 64.0  # local / both: px, the Gaussian over the memory rows' keypoints
novelty_rows: null  # local: every row's self-novelty (memory_local measures 1024 per place)
geometry: none  # none | homography | fundamental (seen here, not only seen)
radius: 24.0  # px: how near the model must map a map row to the feature
geometry_weight: 1.0  # plain + w x (placed - plain)
mining: other_places  # unused by the memory
ratio: 1.0
seed: ${seed}
