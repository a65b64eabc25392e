# @package _global_
# The paper's configuration, pinned key by key so the project's defaults can move without
# moving it (Fei & Tanaka: appearance-cue places at the Ts=100 density, the nuisance predictor
# trained on mutual-NN matches against farthest visual-experience features, top Tn=30 % dropped,
# SVMlight's C, seeded training-set samples, pose-prior place selection):
#   placechange experiment=paper                      # ~2 min on 2 cores with warm features
#   placechange -m experiment=paper dataset.city_seed=0,1,2,3,4
upd: {name: appearance, threshold: null, target_places: null, places_per_frame: 0.038, normalized: true}
anomaly: {scorer: svm, mining: other_places, ratio: 1.0}
selection: {name: pose}
head: {size: 0, rest_weight: 0.0}  # the paper ranks by the scores alone
experiment:
  name: paper
  figures: true
  tn_sweep: []
nuisance:
  enabled: true
  tn: 30.0
  drop: percent
  matcher: mutual
  ratio_test: null
  positives: farthest_experience
  family: null  # = classifier.family
  max_experience: 20000
  max_negatives: 1024
classifier:
  family: linear_svm
  loss: hinge
  c: null
  scaling: l2
  max_points: 2048
  sampling: seeded
