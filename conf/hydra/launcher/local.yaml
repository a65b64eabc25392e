# Local parallel jobs for a sweep, through joblib: `placechange -m hydra/launcher=local
# nuisance.tn=10,30,50` (needs `pip install -e .[launchers]`). The plugin's own
# `hydra/launcher=joblib` runs one job per core; this one runs n_jobs at a time, since every job
# also trains its places on several threads. Each job starts JAX itself: several jobs on one GPU
# need XLA_PYTHON_CLIENT_PREALLOCATE=false (docs/scaling.md). (Not named joblib.yaml: a file
# named like the plugin's config would shadow it and trip Hydra's schema-matching warning.)
defaults:
  - joblib

n_jobs: 2  # jobs at once; -1 = one per core
