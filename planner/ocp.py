"""The C-AWS trajectory NLP in CasADi: assembled from the stage function, compiled, cached, solved.

The formulation — variables, constraint rows, objective — is one interval's, in
:mod:`planner.ocp_stage`; preparing a problem from a search path is :mod:`planner.problem`, its
solver inputs and outputs :mod:`planner.nlp_io`, and the whole optimize-and-verify loop
:mod:`planner.optimizer`. This module holds the NLP's assembly, its solvers and its caches.


The NLP of any horizon is assembled in MX from six *stage* functions (constraints, cost, their
Jacobian block, gradient, Lagrangian gradient and Hessian blocks) mapped over the intervals; the
dynamics rows' ``+I`` on x_{k+1} is the only coupling, so the NLP Jacobian and Hessian are block
structured and passed to the solvers ready-made (IPOPT options / fatrop's function cache). The
stage functions are generated C, compiled once per vehicle and model into a shared library cached
on disk (``$CAWS_CACHE_DIR``, default ``~/.cache/caws-stack/ocp``, keyed by the hash of the source):
evaluation runs at native speed instead of in the SX virtual machine, and a new horizon
costs milliseconds to build instead of the seconds of an expanded SX graph. Everything that
differs between problems of one shape is a solver input: start, goal, rest knots and dt ranges are
variable bounds, limits, margins and box edges constraint bounds, reference poses, κ, λ, dwell and
direction flags, box orientations and steering margins parameters — so an NLP is built once per
``(vehicle, horizon, model, solver options)`` and cached (:func:`get_ocp`) in a bounded LRU
(:data:`NLP_CACHE_ENTRIES` entries, :data:`NLP_CACHE_BYTES` estimated by :func:`nlp_bytes`: a
long-running service meets new horizons without end).
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from bridge.model.vehicle import Vehicle
from bridge.shell import disk_cache
from planner import nlp_disk_cache
from planner.cache import MB, BoundedLru, disk_saves, release_memory
from planner.codegen import compile_functions
from planner.ocp_stage import (
    NM,
    NS,
    NU,
    NX,
    P_BOX,
    P_FIXED,
    P_KE,
    P_KS,
    P_LAM,
    P_REF,
    P_RESUME,
    P_Z,
    ModelOptions,
    n_global_params,
    n_stage_params,
    stage_function,
    wheel_kinds,
)

__all__ = [
    "NM", "NS", "NU", "NX", "NZ", "P_BOX", "P_FIXED", "P_KE", "P_KS", "P_LAM", "P_REF", "P_RESUME", "P_Z",
    "Layout", "ModelOptions", "Ocp", "SolverOptions", "StageFunctions", "bucket_horizon", "build_ocp",
    "cache_stats", "clear_cache", "configure_cache", "get_ocp", "get_stage_functions", "nlp_bytes", "wheel_kinds",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SolverOptions:
    """Numerical settings of the NLP solver (part of :class:`planner.optimizer.OptimizerParams`).

    Defaults were chosen by measurement (``benchmarks/optimize_bench.py``): see the module notes of
    :mod:`planner.optimizer`.
    """

    solver: str = "fatrop"  #: "fatrop" (exploits the stage structure) or "ipopt"
    #: overall (scaled) optimality tolerance. fatrop reaches 1e-4 in ~40 iterations on these
    #: problems but often stalls before 1e-6 (MaxIterExceeded at 500); the primal residual at 1e-4
    #: is ~1e-5 m, well inside the verifier's continuity tolerance — which is what matters.
    tol: float = 1e-4
    constr_viol_tol: float = 1e-6  #: IPOPT: absolute constraint violation at convergence
    acceptable_tol: float = 1e-4  #: "solved to acceptable level" tolerance
    acceptable_iter: int = 10  #: consecutive acceptable iterations before stopping there
    max_iter: int = 300  #: C-AWS car park: p95 152 iterations; beyond ~300 a solve rarely converges (retries do)
    max_wall_time: float = 3.0  #: s, per IPOPT call (a fallback beyond this is not worth waiting for)
    linear_solver: str = "mumps"  #: ma27/ma57 are not shipped with the casadi wheel
    hessian_approximation: str = "exact"  #: or "limited-memory"
    mu_strategy: str = "adaptive"
    #: IPOPT's adaptive barrier oracle. "loqo" (one linear solve per iteration) instead of the
    #: default "quality-function" (several per iteration: 42 % of IPOPT's time on the toy problem):
    #: toy20 31 instead of 37 iterations at half the CPU time; the car park's first 8 (of every 7th)
    #: pairs with IPOPT alone 8/8 instead of 4/8 within ``max_wall_time``, 10 % less CPU.
    mu_oracle: str = "loqo"
    mu_init: float = 1e-1  #: IPOPT's initial barrier parameter
    #: fatrop's initial barrier parameter. 1 rather than 0.1: the warm start sits far inside
    #: some inequality rows and on the boundary of others, and a larger first barrier centres it
    #: before fatrop takes long steps. Synthetic C-AWS suite (``optimize_bench.py``, 30 paths):
    #: 25/30 converged instead of 22/30 at 14 % less CPU; toy20 29 instead of 40 iterations; car
    #: park (12 pairs) 348 vs 351 iterations.
    fatrop_mu_init: float = 1.0
    bound_push: float = 1e-2  #: IPOPT bound_push / bound_frac: keep a good warm start close
    compile: bool = True  #: compile the stage functions to C (cached on disk); else CasADi VM
    compile_flags: tuple[str, ...] = ("-O1",)
    #: "stage": assemble the NLP from mapped (compiled) stage functions and their block derivatives;
    #: "sx": one expanded SX expression with CasADi-generated derivatives (for comparison only:
    #: its build grows to seconds at H ≈ 100)
    assembly: str = "stage"



@dataclass
class Layout:
    """Index bookkeeping of one built NLP (all arrays index into x / p / g)."""

    horizon: int  #: number of intervals H the NLP was built for
    n_wheels: int
    limited: np.ndarray  #: bool (N,), wheels with a steering-limit constraint
    ix: np.ndarray  #: (H+1, NS) indices of stage states in x
    iu: np.ndarray  #: (H, NU) indices of stage controls in x
    ip_stage: np.ndarray  #: (H, NP_STAGE) indices of stage parameters in p
    ip_global: np.ndarray  #: (NP_GLOBAL,) indices of global parameters in p
    ig: dict[str, np.ndarray] = field(default_factory=dict)  #: row groups, each (H, n) indices
    nx: int = 0
    ng: int = 0
    np_: int = 0



# --------------------------------------------------------------------------- stage derivatives

NZ = NS + NU  #: stage decision variables (x_k, u_k)


@dataclass
class StageFunctions:
    """Per-interval functions from which the NLP of any horizon is assembled.

    With ``g_k = [x_{k+1} − Φ(x_k, u_k); path rows]`` only the first block depends on x_{k+1}
    (linearly, +I), so the NLP Jacobian and Lagrangian Hessian are block-diagonal assemblies of the
    stage blocks below. Compiling these once per vehicle (small C files) and mapping them over the
    horizon makes a new horizon cost milliseconds to build and each evaluation native speed.
    """

    g: ca.Function  #: (x, u, xn, p, pg) → g_k
    f: ca.Function  #: (x, u, p) → f_k
    jac: ca.Function  #: (x, u, p, pg) → ∂g_k/∂(x_k, u_k)
    grad: ca.Function  #: (x, u, p) → ∂f_k/∂(x_k, u_k)
    grad_l: ca.Function  #: (x, u, p, pg, σ, λ_k) → ∇_(x,u) L_k, with L_k = σ·f_k + λ_kᵀ·g_k
    hess_l: ca.Function  #: (x, u, p, pg, σ, λ_k) → ∇²_(x,u) L_k
    hess_triu: ca.Function  #: its upper triangle (IPOPT)
    counts: dict[str, int]  #: path-row groups in stage order
    row_stride: int  #: rows per stage (dynamics + path rows)
    compiled: bool
    build_s: float


def _stage_derivatives(vehicle: Vehicle, model: ModelOptions) -> tuple[list[ca.Function], dict[str, int]]:
    stage, counts = stage_function(vehicle, model)
    x, u, p, pg = stage.sx_in()
    xn = ca.SX.sym("xn", NS)
    x_next, gpath, f = stage(x, u, p, pg)
    g = ca.vertcat(xn - x_next, gpath)
    z = ca.vertcat(x, u)
    gz = ca.vertcat(-x_next, gpath)  # g without the (linear) x_{k+1} term
    sig = ca.SX.sym("sig")
    lam = ca.SX.sym("lam", g.numel())
    lag = sig * f + ca.dot(lam, gz)
    hess, grad_l = ca.hessian(lag, z)
    # One output each: every mapped call then uses all outputs of the function it maps (a map
    # whose unused outputs are skipped was seen to make repeated IPOPT solves non-deterministic).
    fns = [
        ca.Function("caws_g", [x, u, xn, p, pg], [g]),
        ca.Function("caws_f", [x, u, p], [f]),
        ca.Function("caws_jac", [x, u, p, pg], [ca.jacobian(gz, z)]),
        ca.Function("caws_grad", [x, u, p], [ca.gradient(f, z)]),
        ca.Function("caws_grad_l", [x, u, p, pg, sig, lam], [grad_l]),
        ca.Function("caws_hess_l", [x, u, p, pg, sig, lam], [hess]),
        ca.Function("caws_hess_triu", [x, u, p, pg, sig, lam], [ca.triu(hess)]),
    ]
    return fns, counts


def _cache_dir() -> Path:
    return disk_cache.cache_dir("ocp")


def _compile(fns: list[ca.Function], flags: tuple[str, ...]) -> tuple[list[ca.Function], Path] | None:
    """The stage functions compiled (:func:`planner.codegen.compile_functions`); None if no
    compiler, or the compile failed (the CasADi VM runs them then)."""
    return compile_functions(fns, flags, name="caws_stage", subdir="ocp",
                             what="the NLP stage functions (else the CasADi VM runs them)")


#: Sources whose text decides the stage functions (with the vehicle, model, flags and CasADi
#: version): the content key of the on-disk index below.
_KEY_MODULES = ("planner.ocp_stage", "bridge.model.kinematics", "bridge.model.vehicle", __name__)


def _content_key(vehicle: Vehicle, model: ModelOptions, flags: tuple[str, ...]) -> str:
    """A digest of everything the generated stage code depends on, cheap to compute (the source
    digest of :func:`_compile` needs the derivatives built and the C generated: ~180 ms CPU)."""
    h = hashlib.sha256(repr((vehicle, model, flags, getattr(ca, "__version__", ""))).encode())
    for name in _KEY_MODULES:
        h.update(Path(str(sys.modules[name].__file__)).read_bytes())
    return h.hexdigest()[:20]


def _index_path(key: str) -> Path:
    return _cache_dir() / f"caws_index_{key}.json"


def _load_indexed(key: str) -> tuple[list[ca.Function], dict[str, int]] | None:
    """The compiled stage functions and row counts recorded under ``key`` (None: not recorded, or
    the library is gone)."""
    try:
        doc = json.loads(_index_path(key).read_text())
        lib = _cache_dir() / str(doc["library"])
        if not lib.is_file():
            return None
        counts = {str(k): int(v) for k, v in doc["counts"].items()}
        return [ca.external(name, str(lib)) for name in doc["functions"]], counts
    except (OSError, ValueError, KeyError, TypeError, RuntimeError):
        return None


def _record_index(key: str, lib: Path, fns: list[ca.Function], counts: dict[str, int]) -> None:
    """Write the index entry (atomically; a failure only costs the next process the codegen)."""
    doc = json.dumps({"library": lib.name, "functions": [fn.name() for fn in fns], "counts": counts})
    if not disk_cache.write_atomic(_index_path(key), lambda tmp: Path(tmp).write_text(doc)):
        log.info("stage-function index %s not recorded (disk cache off or not writable)", _index_path(key))


#: Stage functions per (vehicle variant, model variant, compile settings): 4 model variants
#: (obstacles × dwell) per vehicle variant; measured ≈ 6 MB of RSS per entry (CasADi expression
#: graphs plus the loaded library). Bounded at 24 entries / 192 MB estimated (8 MB each).
STAGE_BYTES = 8 * MB
_STAGE_CACHE = BoundedLru(24, 24 * STAGE_BYTES, sizer=lambda key, sf: STAGE_BYTES, name="stage functions",
                          on_evict=release_memory)


def get_stage_functions(vehicle: Vehicle, model: ModelOptions, options: SolverOptions) -> StageFunctions:
    """The (compiled, cached) stage functions of this vehicle and model."""
    key = (vehicle, model, options.compile, options.compile_flags)
    with _CACHE_LOCK:
        sf = _STAGE_CACHE.get(key)
    if sf is not None:
        return sf
    t0 = time.perf_counter()
    # A process that finds the library recorded under the content key loads it directly (no SX
    # derivatives, no code generation); otherwise build, compile (or find by source digest), record.
    ckey = _content_key(vehicle, model, options.compile_flags) if options.compile else ""
    found = _load_indexed(ckey) if options.compile else None
    compiled: list[ca.Function] | None = None
    if found is not None:
        compiled, counts = found
        fns = compiled
    else:
        fns, counts = _stage_derivatives(vehicle, model)
        built = _compile(fns, options.compile_flags) if options.compile else None
        if built is not None:
            compiled = built[0]
            _record_index(ckey, built[1], fns, counts)
    use = compiled or fns
    sf = StageFunctions(
        g=use[0], f=use[1], jac=use[2], grad=use[3], grad_l=use[4], hess_l=use[5], hess_triu=use[6], counts=counts,
        row_stride=NS + sum(counts.values()), compiled=compiled is not None, build_s=time.perf_counter() - t0,
    )
    with _CACHE_LOCK:
        _STAGE_CACHE.setdefault(key, sf)
        return _STAGE_CACHE[key]


# --------------------------------------------------------------------------- the NLP


@dataclass
class Ocp:
    """A built NLP with its layout; :meth:`solve` runs it."""

    solver: ca.Function
    layout: Layout
    build_s: float  #: s, wall time of the construction (including the stage functions if new)
    options: SolverOptions
    model: ModelOptions
    stage_counts: dict[str, int]
    lock: threading.Lock = field(default_factory=threading.Lock)

    def solve(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any], float]:
        """Run the solver; returns (solution arrays, solver stats, wall time of the call in s)."""
        with self.lock:  # a casadi Function's work memory is not shared safely across threads
            t0 = time.perf_counter()
            out = self.solver(**kwargs)
            wall = time.perf_counter() - t0
            stats = dict(self.solver.stats())
        return {k: np.asarray(v).ravel() for k, v in out.items()}, stats, wall


def _nonzeros(m: ca.MX) -> ca.MX:
    """The nonzeros of ``m`` as a column (column-major order), without copying structure."""
    return ca.sparsity_cast(m, ca.Sparsity.dense(m.nnz(), 1))


def _blockdiag_sparsity(block: ca.Sparsity, n: int, tail: int) -> ca.Sparsity:
    """n copies of ``block`` on the diagonal, then an empty ``tail × tail`` block (x_H)."""
    rl, cl = block.get_triplet()
    r, c = np.asarray(rl), np.asarray(cl)
    b1, b2 = block.size1(), block.size2()
    rows = np.concatenate([r + k * b1 for k in range(n)]).tolist()
    cols = np.concatenate([c + k * b2 for k in range(n)]).tolist()
    return ca.Sparsity.triplet(n * b1 + tail, n * b2 + tail, rows, cols)


def _jac_triplets(jac: ca.Function, n: int, rs: int) -> tuple[np.ndarray, np.ndarray]:
    """Row/column of every Jacobian nonzero: the stage blocks' (in their nonzero order), then the
    +I entries of x_{k+1} in each stage's dynamics rows."""
    rl, cl = jac.sparsity_out(0).get_triplet()
    r, c = np.asarray(rl), np.asarray(cl)
    rows = [r + k * rs for k in range(n)] + [k * rs + np.arange(NS) for k in range(n)]
    cols = [c + k * NZ for k in range(n)] + [(k + 1) * NZ + np.arange(NS) for k in range(n)]
    return np.concatenate(rows), np.concatenate(cols)


def _jac_sparsity(jac: ca.Function, n: int, rs: int) -> ca.Sparsity:
    rows, cols = _jac_triplets(jac, n, rs)
    return ca.Sparsity.triplet(n * rs, n * NZ + NS, rows.tolist(), cols.tolist())


def _jac_order(jac: ca.Function, n: int, rs: int) -> list[int]:
    """Permutation taking [stage nonzeros…, identity ones…] to the global column-major order."""
    rows, cols = _jac_triplets(jac, n, rs)
    key = cols.astype(np.int64) * (n * rs) + rows
    return np.argsort(key, kind="stable").tolist()


def build_ocp(vehicle: Vehicle, horizon: int, model: ModelOptions, options: SolverOptions) -> Ocp:
    """Assemble the NLP for ``horizon`` intervals from mapped stage functions.

    Variables are ordered ``[x_0, u_0, x_1, u_1, …, x_H]`` and every interval's constraint block
    ``[x_{k+1} − Φ(x_k, u_k); path rows_k]`` follows in the same order: fatrop's structure
    detection needs exactly this (gap-closing rows first, +I on x_{k+1}).
    """
    t0 = time.perf_counter()
    if options.assembly == "sx":
        return _build_sx(vehicle, horizon, model, options, t0)
    sf = get_stage_functions(vehicle, model, options)
    n = vehicle.n_wheels
    nps, npg = n_stage_params(n), n_global_params(n)
    H = int(horizon)
    rs = sf.row_stride
    nx = H * NZ + NS
    ng = H * rs
    w = ca.MX.sym("w", nx)
    p = ca.MX.sym("p", H * nps + npg)
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", ng)
    body = ca.reshape(w[: H * NZ], NZ, H)
    X = body[:NS, :]
    U = body[NS:, :]
    Xn = ca.horzcat(X[:, 1:], w[H * NZ :]) if H > 1 else w[H * NZ :]
    P = ca.reshape(p[: H * nps], nps, H)
    PG = ca.repmat(p[H * nps :], 1, H)
    g = ca.vec(sf.g.map(H)(X, U, Xn, P, PG))
    f = ca.sum2(sf.f.map(H)(X, U, P))
    # Jacobian and Hessian straight from the mapped stage nonzeros: one constant permutation
    # (Jacobian: interleave the +I of x_{k+1} in the dynamics rows) and a sparsity cast, instead of
    # H slices, a block concatenation and a sparse addition on every evaluation.
    J = sf.jac.map(H)(X, U, P, PG)
    jac_nz = ca.vertcat(_nonzeros(J), ca.DM.ones(H * NS))[_jac_order(sf.jac, H, rs)]
    jac = ca.sparsity_cast(jac_nz, _jac_sparsity(sf.jac, H, rs))
    grad = ca.densify(ca.vertcat(ca.vec(sf.grad.map(H)(X, U, P)), ca.MX(NS, 1)))
    LF, LAM = ca.repmat(lam_f, 1, H), ca.reshape(lam_g, rs, H)
    LG = sf.grad_l.map(H)(X, U, P, PG, LF, LAM)
    LH = sf.hess_l.map(H)(X, U, P, PG, LF, LAM)
    hess = ca.sparsity_cast(_nonzeros(LH), _blockdiag_sparsity(sf.hess_l.sparsity_out(0), H, NS))
    lam_dyn = ca.reshape(lam_g, rs, H)[:NS, :]  # ∂/∂x_{k+1} of λ_kᵀ(x_{k+1} − …)
    shift = ca.vertcat(lam_dyn, ca.MX(NU, H))
    gl = ca.densify(ca.vertcat(ca.vec(LG), ca.MX(NS, 1)) + ca.vertcat(ca.MX(NZ, 1), ca.vec(shift))[:nx])
    fns = {
        # Used by the Nlpsol base class for the multipliers of the bounds (lam_x); lam_p is unused.
        "grad": ca.Function(
            "nlp_grad", [w, p, lam_f, lam_g], [f, ca.densify(g), gl, ca.densify(ca.MX(p.numel(), 1))],
            ["x", "p", "lam_f", "lam_g"],
            ["f", "g", "grad_gamma_x", "grad_gamma_p"],
        ),
        "jac": ca.Function("nlp_jac_g", [w, p], [ca.densify(g), jac], ["x", "p"], ["g", "jac_g_x"]),
        "grad_ipopt": ca.Function("nlp_grad_f", [w, p], [f, grad], ["x", "p"], ["f", "grad_f_x"]),
        "grad_fatrop": ca.Function("nlp_grad_f", [w, p], [grad], ["x", "p"], ["grad_f_x"]),
        "hess_ipopt": ca.Function(
            "nlp_hess_l", [w, p, lam_f, lam_g],
            [ca.sparsity_cast(_nonzeros(sf.hess_triu.map(H)(X, U, P, PG, LF, LAM)),
                              _blockdiag_sparsity(sf.hess_triu.sparsity_out(0), H, NS))],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
        ),
        "hess_fatrop": ca.Function(
            "nlp_hess_l", [w, p, lam_f, lam_g], [gl, hess], ["x", "p", "lam_f", "lam_g"],
            ["grad_gamma_x", "hess_gamma_x_x"],
        ),
    }
    layout = _layout(vehicle, H, sf.counts)
    solver = _make_solver({"x": w, "p": p, "f": f, "g": g}, fns, options, H, rs)
    build = time.perf_counter() - t0
    log.debug("built %s NLP: H=%d, %d vars, %d rows in %.3f s", options.solver, H, nx, ng, build)
    return Ocp(solver, layout, build, options, model, sf.counts)


def _layout(vehicle: Vehicle, H: int, counts: dict[str, int]) -> Layout:
    n = vehicle.n_wheels
    nps, npg = n_stage_params(n), n_global_params(n)
    rs = NS + sum(counts.values())
    ig: dict[str, np.ndarray] = {"dyn": np.array([k * rs + np.arange(NS) for k in range(H)], dtype=int)}
    off = NS
    for key, cnt in counts.items():
        ig[key] = np.array([k * rs + off + np.arange(cnt) for k in range(H)], dtype=int)
        off += cnt
    return Layout(
        horizon=H, n_wheels=n, limited=np.array([not wh.unlimited for wh in vehicle.wheels]),
        ix=np.array([k * NZ + np.arange(NS) for k in range(H + 1)], dtype=int),
        iu=np.array([k * NZ + NS + np.arange(NU) for k in range(H)], dtype=int),
        ip_stage=np.arange(H * nps).reshape(H, nps), ip_global=np.arange(H * nps, H * nps + npg), ig=ig,
        nx=H * NZ + NS, ng=H * rs, np_=H * nps + npg,
    )


def _build_sx(vehicle: Vehicle, horizon: int, model: ModelOptions, options: SolverOptions, t0: float) -> Ocp:
    """The same NLP as one expanded SX graph; CasADi derives Jacobian and Hessian itself."""
    stage, counts = stage_function(vehicle, model)
    H = int(horizon)
    lay = _layout(vehicle, H, counts)
    nps = n_stage_params(vehicle.n_wheels)
    w = ca.SX.sym("w", lay.nx)
    p = ca.SX.sym("p", lay.np_)
    pg = p[H * nps :]
    g_parts: list[ca.SX] = []
    f: ca.SX | int = 0
    for k in range(H):
        xk = w[lay.ix[k, 0] : lay.ix[k, -1] + 1]
        uk = w[lay.iu[k, 0] : lay.iu[k, -1] + 1]
        xn = w[lay.ix[k + 1, 0] : lay.ix[k + 1, -1] + 1]
        x_next, gk, fk = stage(xk, uk, p[k * nps : (k + 1) * nps], pg)
        g_parts += [xn - x_next, gk]
        f = f + fk
    rs = NS + sum(counts.values())
    solver = _make_solver({"x": w, "p": p, "f": f, "g": ca.vertcat(*g_parts)}, None, options, H, rs)
    return Ocp(solver, lay, time.perf_counter() - t0, options, model, counts)


def _make_solver(
    nlp: dict[str, Any], fns: dict[str, ca.Function] | None, options: SolverOptions, horizon: int, row_stride: int
) -> ca.Function:
    """The IPOPT or fatrop solver; ``fns`` are the assembled derivative functions (None: let
    CasADi generate them, for the SX assembly)."""
    common: dict[str, Any] = {"print_time": False, "error_on_fail": False, "calc_lam_p": False}
    if options.solver == "ipopt":
        ipopt: dict[str, Any] = {
            "print_level": 0,
            "sb": "yes",
            "tol": options.tol,
            "constr_viol_tol": options.constr_viol_tol,
            "acceptable_tol": options.acceptable_tol,
            "acceptable_iter": options.acceptable_iter,
            "max_iter": options.max_iter,
            "max_wall_time": options.max_wall_time,
            "linear_solver": options.linear_solver,
            "hessian_approximation": options.hessian_approximation,
            "mu_strategy": options.mu_strategy,
            "mu_oracle": options.mu_oracle,
            "mu_init": options.mu_init,
            "bound_push": options.bound_push,
            "bound_frac": options.bound_push,
        }
        if fns is not None:
            common["cache"] = {
                "nlp_jac_g": fns["jac"], "nlp_grad_f": fns["grad_ipopt"], "nlp_hess_l": fns["hess_ipopt"],
                "nlp_grad": fns["grad"],
            }
        return ca.nlpsol("caws", "ipopt", nlp, {**common, "ipopt": ipopt})
    if options.solver == "fatrop":
        # Row types: per stage the NS dynamics rows are equalities, the path rows inequalities.
        equality = ([True] * NS + [False] * (row_stride - NS)) * horizon
        fatrop: dict[str, Any] = {
            "print_level": 0,
            "tol": options.tol,
            "max_iter": options.max_iter,
            "mu_init": options.fatrop_mu_init,
        }
        if fns is not None:
            common["cache"] = {
                "nlp_jac_g": fns["jac"], "nlp_grad_f": fns["grad_fatrop"], "nlp_hess_l": fns["hess_fatrop"],
                "nlp_grad": fns["grad"],
            }
        # The stage structure is known exactly, so declare it: casadi's automatic detection costs
        # O(H²) at init, a manual declaration next to nothing.
        structure: dict[str, Any] = {
            "structure_detection": "manual", "N": horizon,
            "nx": [NS] * (horizon + 1), "nu": [NU] * horizon + [0], "ng": [row_stride - NS] * horizon + [0],
        }
        return ca.nlpsol(
            "caws", "fatrop", nlp, {**common, **structure, "equality": equality, "fatrop": fatrop}
        )
    raise ValueError(f"unknown solver {options.solver!r} (use 'ipopt' or 'fatrop')")


# --------------------------------------------------------------------------- cache

#: Horizons NLPs are built for (:attr:`planner.optimizer.OptimizerParams.buckets`): steps of
#: ≤ 1/8 above 32, so the extra knots cost at most ~12 % more solve time.
DEFAULT_BUCKETS = (
    8, 12, 16, 20, 24, 28, 32, 36, 40, 45, 50, 56, 63, 71, 80, 90, 101, 113, 127, 143, 161, 181, 203, 228,
    256, 288, 324, 364, 410, 461, 518,
)


def bucket_horizon(h: int, buckets: tuple[int, ...] | None) -> int:
    """The horizon to build for ``h`` intervals: the smallest bucket ≥ h (h itself without buckets
    or beyond the largest)."""
    if buckets:
        for b in buckets:
            if b >= h:
                return int(b)
    return int(h)


def nlp_bytes(horizon: int) -> int:
    """Estimated resident bytes of one built *and solved* NLP of ``horizon`` intervals.

    Measured on the car park (baggage carrier, fatrop, RSS growth per new horizon in a long-running
    planner, 30 plans): 0.5–0.7 MB per interval (H = 68: +41 MB, H = 106: +46 MB, H = 127: +70 MB);
    the build alone is small (H = 160: +18 MB), the solver's work memory comes with the first solve.
    Modelled conservatively as 2 MB + 0.7 MB per interval.
    """
    return int(2 * MB + 0.7 * MB * max(int(horizon), 0))


#: Bounds of the NLP cache (one entry per vehicle, horizon, model variant and solver options).
#: 16 entries / 160 MB estimated: 2–4 car-park NLPs of a typical 60–90 intervals (44–65 MB each by
#: :func:`nlp_bytes`; measured: 32 built and solved NLPs of 40 car-park plans grew a process by
#: 1.0 GB, 32 MB each). The bytes bind, not the count: a long-running planner meets a new horizon
#: with most requests anyway (40 car-park plans: 37 distinct NLPs). A miss costs a disk load
#: (40–120 ms) or a build (36 / 85 / 200 ms at H = 30 / 60 / 100, growing faster than H inside
#: CasADi's fatrop interface); :func:`configure_cache` changes the bounds.
NLP_CACHE_ENTRIES = 16
NLP_CACHE_BYTES = 160 * MB

_CACHE = BoundedLru(NLP_CACHE_ENTRIES, NLP_CACHE_BYTES, sizer=lambda key, ocp: nlp_bytes(_horizon_of(key)),
                    name="NLP cache", on_evict=release_memory)
_CACHE_LOCK = threading.RLock()


def _horizon_of(key: object) -> int:
    """The horizon of an NLP cache key ``(vehicle, horizon, model, options)``."""
    return int(key[1]) if isinstance(key, tuple) else 0


def configure_cache(max_entries: int | None = None, max_bytes: int | None = None) -> None:
    """Set the NLP cache's bounds (count, estimated bytes), e.g. from a service's flags."""
    _CACHE.resize(max_entries, max_bytes)


def cache_stats() -> dict[str, Any]:
    """The NLP and stage-function caches' entries, estimated bytes, hits and evictions."""
    return {"nlp": _CACHE.stats(), "stages": _STAGE_CACHE.stats()}


def get_ocp(vehicle: Vehicle, horizon: int, model: ModelOptions, options: SolverOptions) -> tuple[Ocp, bool]:
    """The cached NLP for this shape, building it on first use. Returns (ocp, was_built_now)."""
    key = (vehicle, int(horizon), model, options)
    with _CACHE_LOCK:
        ocp = _CACHE.get(key)
    if ocp is not None:
        return ocp, False
    ocp = _load_or_build(vehicle, int(horizon), model, options)
    with _CACHE_LOCK:
        _CACHE.setdefault(key, ocp)
        return _CACHE[key], True


def _load_or_build(vehicle: Vehicle, horizon: int, model: ModelOptions, options: SolverOptions) -> Ocp:
    """The NLP from the on-disk solver cache of :mod:`planner.nlp_disk_cache` (a new process skips
    the build), else built and stored there."""
    t0 = time.perf_counter()
    key = nlp_disk_cache.solver_key(vehicle, horizon, model, options)
    hit = nlp_disk_cache.load(key)
    if hit is not None:
        solver, counts = hit
        return Ocp(solver, _layout(vehicle, horizon, counts), time.perf_counter() - t0, options, model, counts)
    ocp = build_ocp(vehicle, horizon, model, options)
    if disk_saves():
        nlp_disk_cache.store(key, ocp.solver, ocp.stage_counts)
    return ocp


def clear_cache(stages: bool = False) -> None:
    """Drop every cached NLP (and with ``stages`` the in-memory stage functions too)."""
    with _CACHE_LOCK:
        _CACHE.clear()
        if stages:
            _STAGE_CACHE.clear()
