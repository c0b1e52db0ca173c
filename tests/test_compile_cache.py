"""Tests of experiments.compile_cache: which folder the binaries' compilation cache uses.

That a binary really fills it is checked by tests/test_train.py::test_binary_smoke.
"""

import jax
import pytest
from absl import flags
from absl.testing import flagsaver

from experiments import compile_cache


@pytest.fixture(autouse=True)
def parsed_flags_and_config():
    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
    old = jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_compilation_cache_dir", old)


def test_default_is_the_workdirs_folder(tmp_path):
    jax.config.update("jax_compilation_cache_dir", None)
    with flagsaver.flagsaver(compilation_cache=""):
        assert compile_cache.enable(str(tmp_path)) == str(tmp_path / "jax_cache")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "jax_cache")


def test_the_environments_folder_wins_over_the_workdir(tmp_path):
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "env"))  # as JAX reads it
    with flagsaver.flagsaver(compilation_cache=""):
        assert compile_cache.enable(str(tmp_path)) == str(tmp_path / "env")


def test_the_flag_wins_and_off_leaves_the_config_alone(tmp_path):
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "env"))
    with flagsaver.flagsaver(compilation_cache=str(tmp_path / "flag")):
        assert compile_cache.enable(str(tmp_path)) == str(tmp_path / "flag")
    jax.config.update("jax_compilation_cache_dir", None)
    with flagsaver.flagsaver(compilation_cache="off"):
        assert compile_cache.enable(str(tmp_path)) is None
    assert jax.config.jax_compilation_cache_dir is None
