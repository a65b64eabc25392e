# A small flax MLP per place instead of the linear SVM (same bank code).
family: mlp
loss: hinge
c: null
c_points: null  # C as a per-point weight: C * c_points / n for a place of n points
scaling: l2
steps: 300
hidden: 64
learning_rate: 1e-2
place_chunk: 256
threads: 0  # slices of places trained at once, one thread each (0 = one per core)
max_points: 2048
# strided: evenly spaced rows in frame order beyond the caps, the same sets whatever `seed` (a
# retrained bank gives the same answer); seeded: a sample keyed by `seed` (the paper's runs).
sampling: strided
