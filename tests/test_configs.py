"""Every config of bodiff_jax/configs resolves, round-trips through JSON and is what
`bodiff train --config NAME` trains; the demo's configs are the demo's recipe."""

from __future__ import annotations

import json

import pytest

from bodiff_jax import config as config_lib
from bodiff_jax.commands import train as train_cmd
from bodiff_jax.configs import available_configs, get_config, recipes

NAMES = ("tiny", "official", "demo_bodiffusion", "demo_avatarposer", "unet")


def test_every_trained_model_has_a_config():
    assert set(NAMES) <= set(available_configs())


@pytest.mark.parametrize("name", NAMES)
def test_a_config_round_trips_and_resolves_from_the_command_line(name):
    cfg = get_config(name)
    assert config_lib.from_dict(json.loads(json.dumps(config_lib.to_dict(cfg)))) == cfg
    resolved, _ = train_cmd.resolve_config(["--config", name, "--train.num-steps", "3"])
    assert resolved.train.num_steps == 3 and resolved.model == cfg.model


def test_the_demo_configs_are_the_demo_recipe():
    assert get_config("demo_bodiffusion").model == recipes.bodiffusion_model(size="cpu")
    assert get_config("demo_avatarposer").model == recipes.avatarposer_model("single_frame")
    assert get_config("demo_bodiffusion").diffusion == recipes.diffusion_config(size="cpu")
