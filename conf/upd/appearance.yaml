# Appearance cue: keyframe segmentation with NBNN over LCF grids. Give upd.threshold=Ts, or
# upd.target_places=K, or upd.places_per_frame=F (default: the paper's Ts=100 density, 657/17310).
name: appearance
threshold: null
target_places: null
places_per_frame: 0.038
normalized: true
band: 16
