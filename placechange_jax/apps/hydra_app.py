"""The one Hydra bootstrap of the console scripts: where ``conf/`` is, how an app is registered.

Every Hydra app of the project (``placechange``, ``placechange-query``, ``placechange-bank``)
composes from :data:`CONF_DIR`, stores its typed schema in Hydra's ``ConfigStore``
(:func:`register_schema`) and runs inside the project's one-line error boundary
(:func:`hydra_main`): a project error ends the script with ``PROG: error: ...``, not a traceback.
Each app's ``--help`` is its template under ``conf/hydra/help/``; the resolvers those templates
use (the group list, the names of a setting's choices) are registered here, with the app.
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from placechange_jax.config import CONF_DIR, compose_config, paper_config
from placechange_jax.errors import ConfigError, job_boundary, script_boundary

__all__ = [
    "CONF_DIR",
    "compose_config",
    "config_groups",
    "hydra_main",
    "paper_config",
    "register_schema",
    "schema",
]


def schema(node: type) -> Any:
    """A typed OmegaConf node for the dataclass ``node``, writable while Hydra composes into it
    (``OmegaConf.to_object`` gives the frozen dataclass back at the boundary)."""
    from placechange_jax.config import _schema

    return _schema(node)


def register_schema(name: str, node: type) -> None:
    """Stores ``node``'s schema as ``name`` in Hydra's ``ConfigStore`` (a YAML's defaults name it)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=name, node=schema(node))


def config_groups(
    descriptions: Mapping[str, str],
    choices: Mapping[str, str | None],
    conf_dir: str = CONF_DIR,
    only: Sequence[str] | None = None,
) -> str:
    """A help page's list of config groups, read from the YAML files under ``conf_dir``.

    Args:
      descriptions: group -> one-line description (``hydra.help.groups``).
      choices: group -> chosen option (``hydra.runtime.choices``); the chosen one is starred.
      conf_dir: the config tree; its ``hydra/`` folder is Hydra's, not the app's.
      only: the groups to list (an app that takes a few groups); None = every group.

    Returns:
      Two lines per group: the group and its description, then its options. The ``*_schema``
      entries of the ConfigStore are not files here, so they are never offered.
    """
    lines = []
    for folder in sorted(p for p in Path(conf_dir).iterdir() if p.is_dir() and p.name != "hydra"):
        if only is not None and folder.name not in only:
            continue
        options = sorted(f.stem for f in folder.glob("*.yaml"))
        chosen = choices.get(folder.name)
        shown = ", ".join(f"{o}*" if o == chosen else o for o in options)
        lines.append(f"  {folder.name:<12}{descriptions.get(folder.name, '')}")
        lines += textwrap.wrap(shown, 98, initial_indent=" " * 14, subsequent_indent=" " * 14)
    return "\n".join(lines) + "\n"


def choice_names(registry: str) -> str:
    """``A | B | C``: the names of ``placechange_jax.names.<registry>`` (e.g. ``DROP_RULES``),
    for a help page that lists a setting's choices without typing them again."""
    from placechange_jax import names

    return " | ".join(getattr(names, registry))


def register_help_resolvers() -> None:
    """The help templates' resolvers: ``${placechange_groups:DESCRIPTIONS,CHOICES[,ONLY]}``
    (:func:`config_groups`) and ``${placechange_names:REGISTRY}`` (:func:`choice_names`)."""
    from omegaconf import OmegaConf

    def groups(descriptions, choices, only=None) -> str:
        return config_groups(descriptions, choices, only=only)

    OmegaConf.register_new_resolver("placechange_groups", groups, replace=True)
    OmegaConf.register_new_resolver("placechange_names", choice_names, replace=True)


def hydra_main(prog: str, config_name: str, job: Callable[[Any], Any]) -> Callable[[], Any]:
    """The console script ``prog``: Hydra composes ``conf/<config_name>.yaml`` and calls ``job``.

    ``job(dcfg)`` runs inside :func:`placechange_jax.errors.job_boundary` (a multirun's failed
    job is one line and the sweep goes on); the whole script inside ``script_boundary``. An
    install without the config tree (a wheel built without ``conf/``) ends in one line.
    """

    def script() -> Any:
        import hydra

        if not (Path(CONF_DIR) / f"{config_name}.yaml").is_file():
            package = Path(__file__).resolve().parents[1]
            raise ConfigError(
                f"no {config_name}.yaml in {package}/conf nor in {package.parent}/conf: this "
                "install of placechange_jax lacks its config tree (build the wheel from a "
                "checkout with setup.py, or install the checkout editable: pip install -e .)"
            )
        register_help_resolvers()
        app = hydra.main(config_path=CONF_DIR, config_name=config_name, version_base="1.3")
        return app(job_boundary(prog)(job))()

    return script_boundary(prog)(script)
