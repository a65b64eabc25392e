# Nuisance predictor on: drop the top Tn % of a query's features by nuisance score.
enabled: true
tn: 30.0
ratio_test: null
max_experience: 20000
max_negatives: 1024
