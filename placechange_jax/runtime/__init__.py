"""Host execution: place slices over threads (:mod:`.spread`), devices and hosts (:mod:`.shard`),
the memory budget (:mod:`.budget`), files written whole (:mod:`.files`) and progress bars
(:mod:`.progress`). Kernels live in ``ops/``."""
