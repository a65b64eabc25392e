# The SVM anomaly predictor (not the default scorer: that is the place memory, anomaly=memory_local),
# its anomalies (positives) mined as: for each normal feature, the farthest feature of the rest
# of the map (L2).
scorer: svm
mining: farthest
ratio: 1.0
seed: ${seed}
