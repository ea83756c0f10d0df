"""Solver settings: the typed ``solver`` section of a scene."""

from __future__ import annotations

from dataclasses import dataclass

ANALYSES = ("dynamic", "static")
PRECISIONS = ("float32", "float64")
DEVICES = ("auto", "cpu", "cuda")
COUPLINGS = ("monolithic", "hybrid")
#: what a step whose solve did not converge does: stop the run (keeping the last good state as a
#: resumable partial), record it and go on with a warning, or record it and go on quietly
FAILURE_POLICIES = ("error", "warn", "continue")


@dataclass(frozen=True)
class SolverSettings:
    analysis: str = "dynamic"  #: "dynamic" (backward Euler) or "static" (no inertia)
    corotational: bool = True  #: warped stiffness; False gives small-strain linear elasticity
    dt: float = 0.01  #: time step [s] (static: pseudo-time per load increment)
    steps: int = 100
    rayleigh_alpha: float = 0.0  #: C = alpha M + beta K
    rayleigh_beta: float = 0.0
    tolerance: float = 1e-6  #: PCG relative residual
    #: PCG iterations per solve: a guard against a runaway solve, not a speed knob (Jacobi-PCG needs ~2,700
    #: at 1M elements on the bench_step scene, 1,500 on the 160x16x16 cantilever; a capped solve fails)
    max_iterations: int = 10000
    nonlinear_iterations: int = 10  #: static co-rotational fixed-point iterations per load step
    nonlinear_tolerance: float = 1e-6  #: stop when |du| <= tol * |u| in a static load step
    load_step_halving: int = 0  #: static co-rotational: most times a failed load step is split in two (0: never)
    anderson_depth: int = 5  #: static co-rotational: fixed-point iterates Anderson mixing combines (0: plain)
    on_failure: str = "error"  #: FAILURE_POLICIES: a solve that did not converge stops the run, or is marked
    precision: str = "float32"
    device: str = "auto"
    coupling: str = "monolithic"  #: "hybrid": sub-domains solved apart, coupled through the EFG overlap
    overlap_layers: int = 2  #: element rings on each side of an interface that form the overlap
    coupling_iterations: int = 20  #: most coupling iterations per solve (each one more domain-parallel solve)
    coupling_tolerance: float = 1e-3  #: stop them when the interface residual fell by this factor in the solve
    coupling_memory: int = 100  #: interface directions remembered across iterations and steps
    coupling_warmup: int = 60  #: most iterations of a solve that starts (or restarts) with no memory
