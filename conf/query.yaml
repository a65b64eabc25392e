# placechange-query: rank the changes in new images with a trained bank alone (seconds per image).
#   placechange-query bank=outputs/DATE/TIME/bank 'images=[a.png,b.png]' ['positions=[[x,y],[x,y]]']
defaults:
  - query_schema
  - _self_

bank: ???
images: ???
positions: null
pose: frame
places: null
top_k: 100
tn: null
drop: null
figures: true
progress: true

hydra:
  run:
    dir: outputs/query/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
