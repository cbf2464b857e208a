"""Every config option composes against its schema; misspelt keys fail at compose time."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from pipeline.config import register

CONF = Path(__file__).resolve().parents[1] / "conf"
GROUPS = sorted(p.name for p in CONF.iterdir() if p.is_dir() and p.name not in ("experiment",))


def _options():
    for group in GROUPS:
        for yaml in sorted((CONF / group).glob("*.yaml")):
            yield group, yaml.stem


@pytest.fixture(scope="module", autouse=True)
def hydra_ctx():
    register()
    with initialize_config_module(config_module="conf", version_base="1.3"):
        yield


@pytest.mark.parametrize(("group", "option"), list(_options()))
def test_each_option_composes_and_names_its_planner(group, option):
    overrides = [f"{group}={option}"]
    built_in = ("indoor", "outdoor", "array", "dynamic", "generated")
    if group == "dataset" and option not in built_in:
        overrides.append("dataset.path=/nonexistent")
    cfg = compose(config_name="config", overrides=overrides)
    section = OmegaConf.to_container(cfg[group], resolve=True)
    if group != "cluster":
        assert section["impl"].startswith("tasks."), section


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")))
def test_each_experiment_composes(experiment):
    cfg = compose(config_name="config", overrides=[f"+experiment={experiment}"])
    assert cfg.experiment == experiment


def test_misspelt_key_is_refused():
    with pytest.raises(ConfigCompositionException, match="max_ratoi"):
        compose(config_name="config", overrides=["sfm.max_ratoi=0.7"])


def test_wrong_type_is_refused():
    with pytest.raises(ConfigCompositionException, match="n_views"):
        compose(config_name="config", overrides=["dataset.n_views=many"])
