from __future__ import annotations

import numpy as np
import pytest

from opformer_mf.bop.analytic import SphereWorld, write_sphere_dataset


@pytest.fixture(scope="session")
def sphere_world(tmp_path_factory) -> SphereWorld:
    """A small BOP dataset of spheres (4 objects: continuous, discrete and no declared symmetry; 3 per image),
    2 scenes x 6 images of 200 x 150 px with depth, GT, GT info (some instances hidden behind others) and both
    targets files."""
    root = tmp_path_factory.mktemp("bop") / "spheres"
    return write_sphere_dataset(root, n_scenes=2, n_images=6, radii={1: 40.0, 2: 25.0, 3: 60.0, 4: 35.0}, width=200,
                                height=150, focal=200.0, subdivisions=2, seed=3,
                                symmetric={1: "continuous", 2: "discrete"})


@pytest.fixture(scope="session")
def sphere_world_multi(tmp_path_factory) -> SphereWorld:
    """Like sphere_world, but objects may repeat within an image (inst_count > 1), 4 instances per image."""
    root = tmp_path_factory.mktemp("bop_multi") / "spheres"
    return write_sphere_dataset(root, n_scenes=2, n_images=6, radii={1: 40.0, 2: 25.0, 3: 60.0}, width=200,
                                height=150, focal=200.0, subdivisions=2, seed=11, objects_per_image=4, repeats=True,
                                symmetric={1: "continuous", 2: "discrete"})


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
