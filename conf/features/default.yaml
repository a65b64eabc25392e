# SIFT for change ranking; LCF grid for place discovery (dense SIFT needs no weights).
sift:
  nfeatures: 0
  contrast_threshold: 0.04
  edge_threshold: 10.0
  sigma: 1.6
  image_scale: 1.0
lcf:
  extractor: dense_sift
  weights: null
  image_width: 0
  image_height: 0
  grid_step: 32
  patch_size: 12.0
  dtype: float16
workers: 0
chunk_size: 64
progress: true
