# The main job: one configuration end to end. `placechange` (about 2-4 min on 2 cores, cold cache).
name: main
figures: true
tn_sweep: []
