"""The ``placechange`` console script: a Hydra app that converts its config and calls ``run``.

Kept short on purpose: everything else lives in ``pipeline.run(cfg)``, which tests call too.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from placechange_jax.config import Config, register_configs

register_configs()

# The config tree lives at the repository top (`conf/`); the project installs in editable mode.
CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def main(dcfg: DictConfig) -> float | None:
    from placechange_jax import pipeline  # import after Hydra has parsed argv: --help stays fast

    # Hydra logs at INFO; JAX's backend probing at that level is noise.
    logging.getLogger("jax").setLevel(logging.WARNING)

    cfg: Config = OmegaConf.to_object(dcfg)
    cfg = pipeline.with_output_dir(cfg, HydraConfig.get().runtime.output_dir)
    summary = pipeline.run(cfg)
    return summary.get("mean_rank") if summary else None


if __name__ == "__main__":
    main()
