# Logging of an app that has no run folder (placechange-bank): every log line on stderr only, so
# that stdout carries results only (`placechange-bank info ... | python -m json.tool`); no log
# file. JAX's backend probing logs at INFO ("Unable to initialize backend 'tpu'"): its loggers
# start at WARNING.
version: 1
formatters:
  simple:
    format: "%(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
root:
  level: INFO
  handlers: [console]
loggers:
  jax:
    level: WARNING
disable_existing_loggers: false
