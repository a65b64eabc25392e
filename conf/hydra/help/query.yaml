# `placechange-query --help`: the query app's own page (Hydra's help template; `--hydra-help` is
# Hydra's). One line (or two) per argument of apps.query.QueryConfig: tests/test_help.py checks
# that every field of it is here.
app_name: placechange-query

template: |
  placechange-query: rank the changes in new images with a trained bank alone (no map, no
  features). Each image's place comes from its position (pose prior) or, without one, from
  the keyframe nearest its LCF grid (NBNN); the bank's nuisance rule and change scorer order
  its features.

  Usage: placechange-query bank=DIR images=LIST|DIR [KEY=VALUE ...] [--cfg job] [--help]

  == Arguments ==
  bank=DIR            the bank directory: a run's bank/ folder (required)
  images=LIST|DIR     'images=[a.png,b.png]', or a folder: every image in it, sorted (required)
  positions=LIST      one [x, y] per image, metres in the map's frame: 'positions=[[x,y],[x,y]]';
                      none: each image's place is its nearest keyframe by NBNN (no GPS)
  pose=MODE           with positions, the place of the nearest: ${placechange_names:POSE_MODES}
                      (frame: map pose, mean: place mean, keyframe: keyframe pose)
  places=LIST         choose among these place ids only, e.g. one source's: 'places=[0,1,2]'
  top_k=N             changes drawn per image
  tn=T                the nuisance rule's Tn, percent of a query's features (default: the bank's)
  drop=RULE           the nuisance rule, ${placechange_names:DROP_RULES} (default: the bank's)
  max_drop=SHARE      the decision rule's cap on the share dropped (default: the bank's)
  weight=W            the soft rule's nuisance weight (default: the bank's)
  head=K              the best K survivors re-ordered by their spatial support (default: the bank's; 0: off)
  rest_weight=W       past the head, each score blended with its neighbours' by W (default: the bank's; 0: off)
  absent_weight=W     inside the head, what the query no longer shows of its reference frame, by W (default: the bank's; 0: off)
  absent_size=K       the head's length for an image that reads the absence (default: the bank's; 0: head)
  figures=BOOL        one PNG per image with its top_k changes, and index.html over them
  progress=BOOL       a progress bar over the images
  output_dir=DIR      where changes.csv, query.json, the PNGs and index.html go

  == Config ==
  The defaults (KEY=VALUE overrides any):

  $CONFIG
  Example:
    placechange-query bank=outputs/DATE/TIME/bank images=new_frames/ top_k=20
  Results go to output_dir; stdout has one line per image (its place, the features kept), the
  logs go to stderr. Hydra's own options: --hydra-help. More: README.md.
