"""Shared fixtures: Warp on the CPU with a warm kernel cache, small meshes, and a model builder."""

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp-cache"))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import warp as wp  # noqa: E402

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING

from simulate.model import Material, Model  # noqa: E402
from simulate.voxel_mesh import voxel_hex_mesh  # noqa: E402


def test_devices() -> list[str]:
    """Every Warp test runs on the CPU; on a machine with CUDA it runs there too."""
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


test_devices.__test__ = False


def block_model(shape=(6, 2, 2), spacing=(0.01, 0.01, 0.01), E=1e6, nu=0.3, density=1000.0, direction=None,
                origin=(0.0, 0.0, 0.0)) -> Model:
    labels = np.ones(shape, dtype=np.int32)
    mesh = voxel_hex_mesh(labels, np.array(spacing), np.array(origin),
                          np.eye(3) if direction is None else np.asarray(direction), {1: 0})
    return Model(mesh=mesh, materials=(Material("m", 1, E, nu, density),))


@pytest.fixture
def rng():
    return np.random.default_rng(123)


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def constant_strain_stress(A: np.ndarray, E: float = 1e6, nu: float = 0.3) -> np.ndarray:
    """(3, 3) Cauchy stress of the displacement field u = A x (+ c) in an isotropic material."""
    from simulate import hex8

    eps = 0.5 * (A + A.T)
    s = hex8.isotropic_elasticity(E, nu) @ np.array([eps[0, 0], eps[1, 1], eps[2, 2], 2 * eps[0, 1],
                                                     2 * eps[1, 2], 2 * eps[2, 0]])
    return np.array([[s[0], s[3], s[5]], [s[3], s[1], s[4]], [s[5], s[4], s[2]]])


def interrupt_simulation_at(monkeypatch, step_index: int):
    """Make Simulation.step raise KeyboardInterrupt once the run has done ``step_index`` steps (as Ctrl-C
    there would); returns the function that puts the real step back."""
    from simulate.simulation import Simulation

    real_step = Simulation.step

    def failing_step(self):
        if self.step_index == step_index:
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(Simulation, "step", failing_step)
    return lambda: monkeypatch.setattr(Simulation, "step", real_step)
