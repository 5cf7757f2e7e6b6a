"""Shared fixtures: a small generated benchmark (one scenario of every type) in a temporary cache."""

from __future__ import annotations

import pytest

from sah_cli.scenario.splits import load_split, split_spec


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("sah-cache")


@pytest.fixture(scope="session")
def small_interplan(cache_dir):
    """One scenario of each long-tail type (the first of each type in the interplan split)."""
    return list(load_split(split_spec("interplan", per_type=1), cache_dir, workers=2))


@pytest.fixture(scope="session")
def small_val14(cache_dir):
    """One scenario of each regular nuPlan type (the first of each type in val14)."""
    return list(load_split(split_spec("val14", per_type=1), cache_dir, workers=2))
