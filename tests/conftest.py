"""Shared pytest fixtures: CPU-only JAX and paths to the shared test data."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The renderer's loops unrolled 4 / 2 times instead of 16 / 8: the same images and gradients
# (tests/test_rendering.py::test_unroll_changes_neither_the_image_nor_the_gradients checks
# the default), about 30% less compile time, which dominates the tests on CPU.
os.environ.setdefault("GSPLAT_JAX_UNROLL", "4,2")

import pathlib  # noqa: E402

import pytest  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
SHARED_DATA = (REPO_ROOT.parent / "shared" / "data").resolve()


def _require(path: pathlib.Path, what: str) -> pathlib.Path:
    if not path.exists():
        pytest.skip(f"{what} not found at {path} (expected in ../shared/data beside the repo)")
    return path


@pytest.fixture(scope="session")
def garden_path() -> pathlib.Path:
    """Path to the shared garden scene, ../shared/data/test_garden.npz."""
    return _require(SHARED_DATA / "test_garden.npz", "garden scene")


@pytest.fixture(scope="session")
def bust_path() -> pathlib.Path:
    """Path to the shared bust COLMAP scene folder, ../shared/data/bust."""
    return _require(SHARED_DATA / "bust", "bust scene")


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """A 10-view, 48 x 32 COLMAP scene rendered from 300 known Gaussians (tests/tiny_scene.py),
    built once per session."""
    from tests.tiny_scene import make_tiny_scene

    return make_tiny_scene(tmp_path_factory.mktemp("tiny_scene"))


@pytest.fixture(scope="session")
def smoke_orchard(tmp_path_factory) -> pathlib.Path:
    """The smoke synthetic orchard (configs/orchard.py:smoke) built once per session: photos,
    annotations.json with fruit meshes, trees.json."""
    from configs import orchard as orchard_config
    from orchard import synthetic

    workdir = tmp_path_factory.mktemp("orchard") / "smoke"
    synthetic.make_orchard(orchard_config.get_config("smoke"), workdir)
    return workdir
