# Nuisance predictor off (the baseline).
enabled: false
tn: 0.0
