"""The ``placechange`` console script: a Hydra app that converts its config and calls ``run``.

Kept short on purpose: everything else lives in ``pipeline.run(cfg)``, which tests call too.
``placechange --help`` is the template in ``conf/hydra/help/placechange.yaml``; its group list
comes from :func:`~placechange_jax.apps.hydra_app.config_groups`.
"""

from __future__ import annotations

import logging

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from placechange_jax.apps.hydra_app import CONF_DIR, config_groups, hydra_main
from placechange_jax.config import Config, register_configs

register_configs()

__all__ = ["CONF_DIR", "config_groups", "main", "run_job"]  # CONF_DIR, config_groups: for tests


def run_job(dcfg: DictConfig) -> float | None:
    from placechange_jax import pipeline  # import after Hydra has parsed argv: --help stays fast

    # Hydra logs at INFO; JAX's backend probing at that level is noise.
    logging.getLogger("jax").setLevel(logging.WARNING)

    cfg: Config = OmegaConf.to_object(dcfg)
    cfg = pipeline.with_output_dir(cfg, HydraConfig.get().runtime.output_dir)
    summary = pipeline.run(cfg)
    return summary.get("mean_rank") if summary else None


# The console script: the project's errors end it with one line (errors.py), not a traceback.
main = hydra_main("placechange", "config", run_job)

if __name__ == "__main__":
    main()
