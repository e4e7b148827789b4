"""Experiment configs as code: one module per config, each defining `CONFIG`.

    from bodiff_jax.configs import get_config
    cfg = get_config("tiny")            # bodiff_jax/configs/tiny.py: CONFIG
    cfg = get_config("runs/x/config.json")  # a saved, resolved config

A new config is a new module here (e.g. `avatarposer.py` with `CONFIG = ...`); nothing else
needs to change. Each module's docstring gives its run command, expected time and result.
`recipes.py` is not a config: it builds the CPU-sized configs of `bodiff demo` and the
experiment scripts.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
from pathlib import Path

from bodiff_jax import config as config_lib

__all__ = ["available_configs", "get_config"]

_NOT_CONFIGS = ("recipes",)


def available_configs() -> list[str]:
    """Names of the config modules in this package."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__)
                  if not m.name.startswith("_") and m.name not in _NOT_CONFIGS)


def get_config(name: str):
    """The ExperimentConfig called `name`, or the one stored in a `config.json` file."""
    if name.endswith(".json"):
        path = Path(name)
        try:
            return config_lib.from_dict(json.loads(path.read_text()))
        except OSError as err:
            raise ValueError(f"{path}: cannot read config ({err})") from err
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
    if name not in available_configs():
        raise ValueError(
            f"unknown config {name!r}; available: {', '.join(available_configs())} "
            "(or a path to a config.json)")
    module = importlib.import_module(f"{__name__}.{name}")
    if hasattr(module, "get_config"):
        return module.get_config()
    return module.CONFIG
