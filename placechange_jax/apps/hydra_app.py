"""The one Hydra bootstrap of the console scripts: where ``conf/`` is, how an app is registered.

Every Hydra app of the project (``placechange``, ``placechange-query``, ``placechange-bank``)
composes from :data:`CONF_DIR`, stores its typed schema in Hydra's ``ConfigStore``
(:func:`register_schema`) and runs inside the project's one-line error boundary
(:func:`hydra_main`): a project error ends the script with ``PROG: error: ...``, not a traceback.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from placechange_jax.errors import job_boundary, script_boundary

__all__ = ["CONF_DIR", "hydra_main", "register_schema", "schema"]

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
