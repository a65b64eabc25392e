# The SVM anomaly predictor (not the default scorer: that is the place memory, anomaly=memory_local),
# its anomalies (positives) mined as: a seeded sample of the other places' features (revisits
# of the place left out).
scorer: svm
mining: other_places
ratio: 1.0
seed: ${seed}
