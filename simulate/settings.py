"""Solver settings: the typed ``solver`` section of a scene."""

from __future__ import annotations

from dataclasses import dataclass

ANALYSES = ("dynamic", "static")
PRECISIONS = ("float32", "float64")
DEVICES = ("auto", "cpu", "cuda")
COUPLINGS = ("monolithic", "hybrid")
#: the PCG's preconditioner: the inverse diagonal, a geometric multigrid V-cycle (simulate.preconditioner), or
#: pyamg smoothed aggregation with the rigid-body modes as a V-cycle (simulate.amg; pyamg on the host)
PRECONDITIONERS = ("jacobi", "multigrid", "amg")
MULTIGRID_SMOOTHING = ("auto", "on", "off")
#: the geometric hierarchy's coarse operators: Galerkin products P^T A P, or the coarse cells rediscretised as
#: hexahedra of their fine elements' volume-averaged (Voigt) Lame parameters (simulate.multigrid)
MULTIGRID_COARSE = ("galerkin", "rediscretised")
#: deflate the rigid motions of small stiff clusters (simulate.deflation): auto where the mesh has any, or off
DEFLATION = ("auto", "off")
#: multigrid_smoothing auto: on for a stiffness contrast (largest E / smallest E) of at least this, on meshes
#: up to this many elements (the host assembly needs about 14 KB each). Measured (bench_multigrid, 27k
#: elements, one-voxel layer): trilinear 10 / 54 / 55 iterations at contrast 1 / 1e4 / 1e6, smoothed 9 / 18 / 19
SMOOTHING_AUTO_CONTRAST = 100.0
SMOOTHING_AUTO_ELEMENTS = 60_000
#: the geometric cycle's fine smoother uses the 3x3 node blocks (rotation invariant) where some material's
#: Poisson ratio is at least this (the directions couple): measured, the MNI152 octree (nu 0.45) took 825
#: instead of 1,042 CG iterations in its 6 mm load step (20.6 s instead of 23.9 s); the steak of bench_step
#: (nu 0.333) 59 instead of 61 in 4 steps, but 0.258 instead of 0.211 s a step on the CPU (the blocks cost)
BLOCK_SMOOTHING_NU = 0.4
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
    preconditioner: str = "multigrid"  #: PRECONDITIONERS (the hybrid's domain solves: multigrid or else Jacobi)
    #: MULTIGRID_SMOOTHING: smooth the multigrid's prolongations (operator-dependent interpolation across
    #: stiffness jumps; assembles the fine operator on the host); auto: SMOOTHING_AUTO_CONTRAST and _ELEMENTS.
    #: Off by default: measured, it helps a thin stiff layer (54 -> 18 iterations, bench_multigrid); the MNI152
    #: measurement that made it the default (3,441 off, >6,000 on) had a wrong Jacobi diagonal at hanging nodes:
    #: with the right one 440 off, 377 on (before deflation; RESULTS.md "Real data")
    multigrid_smoothing: str = "off"
    #: after a cut, smooth the multigrid's fine transfer (P_s = (I - omega S D^-1 A) P, S the rows smoothed) at
    #: every node a cut copied and this many element rings around them, where it is not smoothed everywhere
    #: (simulate.hierarchy_patch): the coarse functions then follow the crack's walls; 0: off
    crack_smoothing: int = 0
    #: MULTIGRID_COARSE; galerkin by measurement (benchmarks/RESULTS.md, "Galerkin or rediscretised")
    multigrid_coarse: str = "galerkin"
    #: DEFLATION: around whichever preconditioner, deflate the rigid motions of stiff clusters that hang on softer
    #: tissue by an edge or a corner (simulate.deflation; MNI152 octree, 6 mm: 440 -> 160 host CG iterations)
    deflation: str = "auto"
    device: str = "auto"
    #: sum every node's element contributions in a fixed order (bit-identical runs on CUDA); False scatters
    #: them with float atomics: measured on an H100 at 1M elements, the float32 product 0.174 ms instead of
    #: 0.408 ms, and two runs differ in the last bits (the CPU is bit-identical either way)
    reproducible: bool = True
    coupling: str = "monolithic"  #: "hybrid": sub-domains solved apart, coupled through the EFG overlap
    overlap_layers: int = 2  #: element rings on each side of an interface that form the overlap
    coupling_iterations: int = 20  #: most coupling iterations per solve (each one more domain-parallel solve)
    coupling_tolerance: float = 1e-3  #: stop them when the interface residual fell by this factor in the solve
    coupling_memory: int = 100  #: interface directions remembered across iterations and steps
    coupling_warmup: int = 60  #: most iterations of a solve that starts (or restarts) with no memory
