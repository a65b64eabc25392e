# placechange-bank OP bank=DIR ...: info | versions | restore version=N | remove 'places=[..]' |
# add / retrain dataset=NAME [dataset.KEY=...] (these retrain places: about a pipeline run's time).
defaults:
  - bank_schema
  - paths: default
  - nuisance: null  # a real walk's dataset selects nuisance=off here too; add / retrain train with the bank's own settings
  - dataset: null
  - override hydra/job_logging: terminal  # logs on stderr only (stdout: the JSON; no log file)
  - override hydra/hydra_logging: placechange
  - override hydra/help: bank
  - _self_

op: info
bank: ???
places: null
version: null
set: null

hydra:
  output_subdir: null
  run:
    dir: .
  job:
    chdir: false
