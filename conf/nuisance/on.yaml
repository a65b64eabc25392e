# Nuisance predictor on: drop the top Tn % of a query's features by nuisance score.
# Every default below is the paper's nuisance predictor but `positives`, chosen on the validation
# cities (README, "The nuisance stage"); `experiment=paper` pins the paper's farthest_experience.
enabled: true
tn: 30.0
drop: percent  # percent (top Tn %) | decision (drop features with nuisance score > 0)
matcher: mutual  # mutual (the paper) | ratio (+ Lowe's test both sides) | track (>= min_track frames)
ratio: 0.8  # matcher=ratio
min_track: 3  # matcher=track
ratio_test: null  # mutual/track: optional Lowe ratio on the a->b side only
positives: unmatched  # unmatched (map features matched in neither neighbour frame) | farthest_experience (the paper) | random_experience
max_experience: 20000
max_negatives: 1024
