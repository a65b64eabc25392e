# Nuisance predictor on: its place's predictor scores every query feature as nuisance or not;
# the drop rule uses the score (default: ranks likely nuisances lower, drops nothing). Every
# default below is the paper's nuisance predictor but `positives`, `matcher` and `drop`,
# chosen on the validation cities (README, "The nuisance stage"); `experiment=paper` pins the
# paper's farthest_experience positives, mutual-NN matcher and top-Tn % rule.
enabled: true
tn: 30.0  # drop=percent only
drop: soft  # soft (drop nothing, rank lower; chosen on validation) | decision (drop features with nuisance score > 0) | percent (the paper: top Tn %)
max_drop: 0.7  # decision: never drop more than 70 % of a query's features (chosen on validation)
weight: 0.5  # soft: rank by the standardised change score less weight x the standardised nuisance score
matcher: ratio  # ratio (mutual NN + Lowe's test both sides) | mutual (the paper) | track (>= min_track frames)
ratio: 0.8  # matcher=ratio
min_track: 3  # matcher=track
ratio_test: null  # mutual/track: optional Lowe ratio on the a->b side only
positives: unmatched  # unmatched (map features matched in neither neighbour frame) | farthest_experience (the paper) | random_experience
family: null  # the nuisance predictor's family (linear_svm | mlp); null = classifier.family
max_experience: 20000
max_negatives: 1024
