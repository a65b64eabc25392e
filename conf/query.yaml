# placechange-query: rank the changes in new images with a trained bank alone (seconds per image).
#   placechange-query bank=outputs/DATE/TIME/bank 'images=[a.png,b.png]' ['positions=[[x,y],[x,y]]']
defaults:
  - query_schema
  - override hydra/job_logging: placechange  # logs on stderr and in OUTPUT_DIR/query.log
  - override hydra/hydra_logging: placechange
  - override hydra/help: query
  - _self_

bank: ???
images: ???
positions: null
pose: frame
places: null
top_k: 100
tn: null
drop: null
head: null  # survivors re-ordered by their support (default: the bank's; 0: off)
rest_weight: null  # the survivors past the head blended with their neighbourhood (default: the bank's; 0: off)
figures: true
progress: true
output_dir: outputs/query/${now:%Y-%m-%d}/${now:%H-%M-%S}  # hydra.run.dir follows it

hydra:
  run:
    dir: ${output_dir}
  job:
    chdir: false
