"""experiments/ablate_recipe.py: every recipe it trains is a valid config of the run it starts from."""

import pytest
from conftest import load_experiment

from sssjax.base_config import get_base_config
from sssjax.train import validate_config


@pytest.fixture(scope="module")
def ablate_recipe():
    return load_experiment("ablate_recipe")


def test_every_variant_changes_only_the_keys_it_names(ablate_recipe):
    """Each variant applied to a stored run config (the base config as a run writes it) sets its
    keys to its values, leaves every other key as the run had it and passes the training
    config's checks; a variant naming a key the config lacks is an error naming the key."""
    stored = get_base_config().to_dict()
    flat = _flat(stored)
    for name, overrides in ablate_recipe.VARIANTS.items():
        config = ablate_recipe.variant_config(stored, overrides)
        validate_config(config)
        got = _flat(config.to_dict())
        for key, value in flat.items():
            want = overrides.get(key, value)
            assert got[key] == (list(want) if isinstance(want, tuple) else want), (name, key)
    with pytest.raises(ValueError, match="config has no 'optim.warmup'"):
        ablate_recipe.variant_config(stored, {"optim.warmup": 5})


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out
