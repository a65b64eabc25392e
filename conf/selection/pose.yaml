# Pose prior: the place holding the query's reference frame.
name: pose
seed: ${seed}
