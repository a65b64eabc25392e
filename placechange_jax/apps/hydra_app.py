"""The one Hydra bootstrap of the console scripts: where ``conf/`` is, how an app is registered.

Every Hydra app of the project (``placechange``, ``placechange-query``, ``placechange-bank``)
composes from :data:`CONF_DIR`, stores its typed schema in Hydra's ``ConfigStore``
(:func:`register_schema`) and runs inside the project's one-line error boundary
(:func:`hydra_main`): a project error ends the script with ``PROG: error: ...``, not a traceback.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from placechange_jax.errors import job_boundary, script_boundary

__all__ = ["CONF_DIR", "compose_config", "hydra_main", "paper_config", "register_schema", "schema"]

# The config tree lives at the repository top (`conf/`); the project installs in editable mode.
CONF_DIR = str(Path(__file__).resolve().parents[2] / "conf")


def schema(node: type) -> Any:
    """A typed OmegaConf node for the dataclass ``node``, writable while Hydra composes into it
    (``OmegaConf.to_object`` gives the frozen dataclass back at the boundary)."""
    from placechange_jax.config import _schema

    return _schema(node)


def register_schema(name: str, node: type) -> None:
    """Stores ``node``'s schema as ``name`` in Hydra's ``ConfigStore`` (a YAML's defaults name it)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=name, node=schema(node))


def compose_config(overrides: Sequence[str] = (), config_name: str = "config") -> Any:
    """``conf/<config_name>.yaml`` composed with ``overrides``, as ``placechange OVERRIDES``
    would run it (a frozen :class:`~placechange_jax.config.Config`; ``output_dir`` None).

    For tests and experiments that want a configuration by its overrides; not inside a running
    Hydra app (Hydra is initialised there already).
    """
    import dataclasses

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from placechange_jax.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        dcfg = compose(config_name=config_name, overrides=list(overrides))
    cfg = OmegaConf.to_object(dcfg)
    return dataclasses.replace(cfg, output_dir=None) if config_name == "config" else cfg


def paper_config(**changes: Any) -> Any:
    """The paper's configuration (``experiment=paper``, composed from ``conf/``: the one place
    that pins it), then ``changes`` as dotted keys (``config.replace``)."""
    from placechange_jax.config import replace

    return replace(compose_config(["experiment=paper"]), **changes)


def hydra_main(prog: str, config_name: str, job: Callable[[Any], Any]) -> Callable[[], Any]:
    """The console script ``prog``: Hydra composes ``conf/<config_name>.yaml`` and calls ``job``.

    ``job(dcfg)`` runs inside :func:`placechange_jax.errors.job_boundary` (a multirun's failed
    job is one line and the sweep goes on); the whole script inside ``script_boundary``.
    """
    import hydra

    app = hydra.main(config_path=CONF_DIR, config_name=config_name, version_base="1.3")(
        job_boundary(prog)(job)
    )
    return script_boundary(prog)(app)
