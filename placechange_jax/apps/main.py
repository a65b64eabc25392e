"""The ``placechange`` console script: a Hydra app that converts its config and calls ``run``.

Kept short on purpose: everything else lives in ``pipeline.run(cfg)``, which tests call too.
``placechange --help`` is the template in ``conf/hydra/help/placechange.yaml``; its group list
comes from :func:`config_groups`.
"""

from __future__ import annotations

import logging
import textwrap
from collections.abc import Mapping
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from placechange_jax.apps.hydra_app import CONF_DIR, hydra_main
from placechange_jax.config import Config, register_configs

register_configs()


def config_groups(
    descriptions: Mapping[str, str], choices: Mapping[str, str | None], conf_dir: str = CONF_DIR
) -> str:
    """The help page's list of config groups, read from the YAML files under ``conf_dir``.

    Args:
      descriptions: group -> one-line description (``hydra.help.groups``).
      choices: group -> chosen option (``hydra.runtime.choices``); the chosen one is starred.
      conf_dir: the config tree; its ``hydra/`` folder is Hydra's, not the app's.

    Returns:
      Two lines per group: the group and its description, then its options. The ``*_schema``
      entries of the ConfigStore are not files here, so they are never offered.
    """
    lines = []
    for folder in sorted(p for p in Path(conf_dir).iterdir() if p.is_dir() and p.name != "hydra"):
        options = sorted(f.stem for f in folder.glob("*.yaml"))
        chosen = choices.get(folder.name)
        shown = ", ".join(f"{o}*" if o == chosen else o for o in options)
        lines.append(f"  {folder.name:<12}{descriptions.get(folder.name, '')}")
        lines += textwrap.wrap(shown, 98, initial_indent=" " * 14, subsequent_indent=" " * 14)
    return "\n".join(lines) + "\n"


OmegaConf.register_new_resolver("placechange_groups", config_groups, replace=True)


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
