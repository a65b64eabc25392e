# Time cue: K contiguous chunks. Give upd.num_places=K (or upd.places_per_frame=F).
name: time
num_places: null
places_per_frame: 0.038
