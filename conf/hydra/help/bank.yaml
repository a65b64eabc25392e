# `placechange-bank --help`: the bank app's own page (Hydra's help template; `--hydra-help` is
# Hydra's). One line per operation and per argument of apps.bank.BankAppConfig: tests/test_help.py
# checks that every field of it is here.
app_name: placechange-bank

groups:
  dataset: "add / retrain: the training data (dataset.KEY=VALUE sets its keys)"
  paths: "where that data and its feature cache live (as for placechange)"

template: |
  placechange-bank: the life of a bank (a run's bank/ folder): inspect, grow, shrink, retrain,
  roll back. Every operation but info and versions writes a new version.

  Usage: placechange-bank OP bank=DIR [KEY=VALUE ...] [--cfg job] [--help]

  == Operations (OP) ==
  info                places, bytes per place, versions and settings
  versions            every version: its number, operation, parent and date
  restore version=N   version N written again as the newest version
  remove 'places=[..]'  the bank without those places; the places after them are renumbered
  add dataset=NAME    the places of a new sequence appended (trained like the bank's)
  retrain dataset=NAME  the places of that (already added) source trained again

  == Arguments ==
  op=OP               the operation (the first word may name it alone: placechange-bank info)
  bank=DIR            the bank directory (required)
  places=LIST         remove: the place ids to remove; retrain: the places to retrain (default all)
  version=N           restore: the version to bring back
  dataset=NAME        add / retrain: the training data, one of the dataset group below
  set=LIST            add / retrain: overrides of the bank's recorded config, 'set=[classifier.c=0.5]'
  paths.KEY=VALUE     where the data and the feature cache live (paths group below)
  nuisance=off        unread: a real walk's dataset selects it (as for placechange); add / retrain
                      train the new places with the bank's own recorded nuisance settings

  == Configuration groups ==
  ${placechange_groups:${hydra.help.groups},${hydra.runtime.choices},[dataset,paths]}
  == Config ==
  The defaults (KEY=VALUE overrides any):

  $CONFIG
  Results go to stdout as JSON (placechange-bank info bank=DIR | python -m json.tool), the logs
  to stderr. add and retrain run the pipeline's training stages: about a run's time.
  Hydra's own options: --hydra-help. More: README.md.
