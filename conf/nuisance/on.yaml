# Nuisance predictor on: drop the top Tn % of a query's features by nuisance score.
# Every default below is the paper's nuisance predictor; the other values are documented options.
enabled: true
tn: 30.0
drop: percent  # percent (top Tn %) | decision (drop features with nuisance score > 0)
matcher: mutual  # mutual (the paper) | ratio (+ Lowe's test both sides) | track (>= min_track frames)
ratio: 0.8  # matcher=ratio
min_track: 3  # matcher=track
ratio_test: null  # mutual/track: optional Lowe ratio on the a->b side only
positives: farthest_experience  # farthest_experience (the paper) | unmatched | random_experience
max_experience: 20000
max_negatives: 1024
