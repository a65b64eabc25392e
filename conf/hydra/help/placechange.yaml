# `placechange --help`: the app's own help page (Hydra's help template; `--hydra-help` is Hydra's).
# The group list is built by apps.hydra_app.config_groups from conf/ (schemas left out), so a new option
# appears by itself; a new group needs its one-line description under `groups:` below.
app_name: placechange

header: |
  placechange: which local features of a robot's query image are changes? Place-specific
  change classifiers (a nuisance and an anomaly predictor per place) over places found by
  unsupervised place discovery, trained all at once in JAX (Fei & Tanaka).

footer: |
  Examples:
    placechange dataset.size=tiny upd=time upd.num_places=6 nuisance=off
    placechange -m nuisance.weight=0,0.5,1 upd=baseline,time       (a Hydra multirun)
    placechange --cfg job                                           (print the composed config)
  A run writes summary.json, queries.csv, bank/ (what placechange-query and placechange-bank
  read), the figures and report.html (experiment.figures) into hydra.run.dir.
  The other apps: placechange-query --help, placechange-bank --help, placechange-report --help.
  Hydra's own options: --hydra-help. More: README.md and docs/architecture.md.

groups:
  dataset: "where the map, its visual experience and the loop-closing queries come from"
  features: "SIFT and LCF extraction settings (cached under paths.cache_dir)"
  upd: "unsupervised place discovery: 10-frame baseline, time cue or appearance cue"
  nuisance: "the nuisance predictor and its rule (default soft: nuisances ranked lower, none dropped)"
  anomaly: "the change scorer: the place memory (default), fused, or an SVM on mined anomalies"
  classifier: "the classifier family of both predictors and how its bank is trained"
  selection: "which place's classifiers a query uses: pose prior or a random place"
  paths: "where generated data, feature caches and outputs live"
  experiment: "which experiment the run belongs to (figures, Tn sweep)"
  compute: "devices and hosts: the place axis sharded over devices, jax.distributed"
  row: "one row of the paper's Table A (with experiment=table_a)"

template: |
  ${hydra.help.header}
  Usage: placechange [GROUP=OPTION ...] [KEY=VALUE ...] [-m] [--cfg job] [--help]

  == Configuration groups ==
  Choose one option per group (GROUP=OPTION); * marks the current choice.

  ${placechange_groups:${hydra.help.groups},${hydra.runtime.choices}}
  == Flags ==
  -m, --multirun      run a sweep: every combination of comma-separated values
  -c, --cfg job       print the composed config instead of running (with --resolve: resolved)
  --hydra-help        Hydra's own flags and groups (launchers, sweepers, logging)

  == Config ==
  Override any key (KEY=VALUE); the composed config:

  $CONFIG
  ${hydra.help.footer}
