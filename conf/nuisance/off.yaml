# Nuisance predictor off (the baseline); the default is nuisance=on with the soft rule.
enabled: false
tn: 0.0
