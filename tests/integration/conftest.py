"""Fixtures shared by the integration tests."""

from __future__ import annotations

import re
import shutil

import pytest

from iiwa_comanip.resources import config_dir
from iiwa_comanip.runtime.config import Config, load_config


@pytest.fixture(scope="session")
def twisting_config(tmp_path_factory: pytest.TempPathFactory) -> Config:
    """The shipped config with ``torque_about_midpoint`` in every profile: the simulated operator's twist
    (opposite arm forces) turns the platform (the heading band's runs)."""
    d = tmp_path_factory.mktemp("twist") / "config"
    shutil.copytree(config_dir(), d)
    prof = d / "profiles.toml"
    text, n = re.subn(r"^(\[profile\.[^\]]+\]\n)", r"\1torque_about_midpoint = true\n", prof.read_text(),
                      flags=re.MULTILINE)
    assert n >= 2 and "torque_about_midpoint = true\ntorque_about_midpoint" not in text
    prof.write_text(text)
    return load_config(d / "robot.toml")
