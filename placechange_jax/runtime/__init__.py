"""Host execution: place slices over threads (:mod:`.spread`), devices and hosts (:mod:`.shard`),
the memory budget (:mod:`.budget`), files written whole (:mod:`.files`), progress bars
(:mod:`.progress`) and JAX's compilation cache for later runs (:mod:`.compile_cache`). Kernels
live in ``ops/``."""
