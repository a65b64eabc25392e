# placechange: the main job. `placechange --help` lists the groups; `placechange --cfg job` prints the config.
defaults:
  - config_schema
  - features: default
  - upd: baseline  # chosen on the validation cities (README, "The nuisance stage")
  - nuisance: "on"
  - anomaly: memory_local  # chosen on validation: cities 100-104, TSUNAMI 0-49, Gardens Point 0-99 (docs/results.md)
  - classifier: linear_svm
  - selection: pose
  - paths: default
  - dataset: synthetic  # after nuisance: a real walk's dataset turns the nuisance stage off (conf/dataset/folder.yaml)
  - experiment: main
  - compute: default
  - row: null
  - override hydra/help: placechange
  - override hydra/job_logging: placechange  # logs on stderr and in RUN_DIR/main.log
  - override hydra/hydra_logging: placechange
  - _self_

seed: 0

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
