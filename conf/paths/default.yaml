# Everything that outlives a run lives under root (override: paths.root=DIR or $PLACECHANGE_HOME).
root: ${oc.env:PLACECHANGE_HOME,${oc.env:HOME}/.cache/placechange_jax}
data_dir: ${.root}/data
cache_dir: ${.root}/features
compile_cache: ${.root}/jax  # JAX's compiled programs, reused by later runs (null: off)
