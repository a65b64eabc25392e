# Devices and hosts (docs/scaling.md). The place axis is sharded over every visible device when
# there is more than one (shard: auto | on | off); distributed: true starts jax.distributed
# first (SLURM: `srun placechange compute.distributed=true`, the rest detected).
shard: auto
distributed: false
coordinator_address: null
num_processes: null
process_id: null
# Working-set bound (bytes) of the chunked stages: bank training gathers places, successive-
# frame matching pads frame pairs, in chunks that fit it. null: 1/4 of the available memory.
max_bytes: null
