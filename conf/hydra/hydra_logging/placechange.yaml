# Hydra's own log lines (a multirun's "Launching N jobs", its sweep folder) on stderr, as every
# log line of the apps (`override hydra/hydra_logging: placechange`): stdout carries results only.
version: 1
formatters:
  simple:
    format: "[%(asctime)s][HYDRA] %(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
root:
  level: INFO
  handlers: [console]
disable_existing_loggers: false
