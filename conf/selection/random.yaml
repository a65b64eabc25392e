# "random ref": a seeded uniformly random place per query.
name: random
seed: ${seed}
