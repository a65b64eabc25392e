# The apps' logging (`override hydra/job_logging: placechange`): every log line on stderr and in
# the run folder's <job>.log, so that stdout carries results only. JAX's backend probing logs at
# INFO ("Unable to initialize backend 'tpu'"): its loggers start at WARNING.
version: 1
formatters:
  simple:
    format: "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
loggers:
  jax:
    level: WARNING
disable_existing_loggers: false
