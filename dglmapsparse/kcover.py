"""The K-Cover ILP of the paper's appendix (after Lynen et al. 2020, Dymczyk et al. 2015, Park et
al. 2013), for a binary visibility matrix A (images × points):

    minimize  qᵀx + λ·1ᵀζ   subject to   A x + ζ ≥ b·1,   Σ x = n_desired,   x ∈ {0,1}^N_p,  ζ ≥ 0

with q_i = max_j c_j − c_i, c_i the number of images that see point i (or any per-point weight in
place of c: a GNN's scores for the selection rule ``cover``). ζ is declared continuous:
for binary x and integer A, b the optimal ζ_l = max(0, b − A_l x) is an integer anyway, and the
MIP the solvers see is smaller. Images that see no point are dropped (their ζ_l = b whatever x is,
a constant λ·b each): ``KCoverResult.info["n_images_without_points"]`` counts them.

Solvers: ``cbc`` (PuLP and its bundled CBC, the user's choice), ``highs`` (highspy fed the sparse
matrix directly), and ``lp-round`` (HiGHS's LP relaxation, rounded by keeping the n_desired points
of largest fractional value; its gap is certified against the LP bound).

What decides a result never depends on the machine's speed: the MIP solvers stop at a
branch-and-bound node limit (``max_nodes``), run on one thread, keep their best incumbent there
and report their own bound and gap (status ``node limit``), so the same problem gives the same
selection on a loaded machine, a slower CPU or under ``--jobs``. The wall-clock ``time_limit`` is
only a safety stop: a solve still running then is killed and fails (``SolverTimeout``), it never
hands back whatever incumbent it held. CBC runs as a child process of ours (PuLP writes the MPS
file and reads the solution, in a temporary folder of ours), so an interrupt or SIGTERM kills it
and removes its files.

May import: io_utils.
"""

import logging
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .io_utils import InputError

logger = logging.getLogger(__name__)

SOLVERS = ("cbc", "highs", "lp-round")
MAX_NODES = 1000  # branch-and-bound nodes per MIP solve (measured: docs/selection.md)
STATUSES = ("optimal", "node limit", "lp-rounded")


class NoSolution(RuntimeError):
    """The solver stopped (node limit) without any feasible selection: not bad input (the same
    problem may solve with more nodes), so the CLI exits 1 ("failed"), not 2 ("error")."""

    def __init__(self, problem, build_seconds, solve_seconds):
        super().__init__(problem + "; give it more --max-nodes or try --solver lp-round")
        self.problem = problem
        self.build_seconds, self.solve_seconds = build_seconds, solve_seconds


class SolverTimeout(RuntimeError):
    """The safety stop: a solve still running after ``time_limit`` seconds is killed and fails,
    since keeping its incumbent would make the result depend on the machine's speed."""

    def __init__(self, solver, seconds):
        super().__init__(
            f"{solver} was still solving after {seconds:g} s, the safety stop (--time-limit): no selection kept,"
            " since one cut off by a clock would depend on the machine; give it more seconds or fewer --max-nodes"
        )


class SolverFailed(RuntimeError):
    """The solver itself failed (CBC exited non-zero or wrote no solution): one line, naming its log."""


@dataclass
class KCoverConfig:
    b: int = 30  # points each image should keep (paper: 30)
    # λ must be large against max(q) = max(c) for the coverage rows to bind at all (see
    # ../shared/notes/synthetic-world-probe.md: λ = 10 ignored them, λ = 1000 worked)
    slack_weight: float = 1000.0
    solver: str = "cbc"  # PuLP + its bundled CBC, the user's choice; lp-round for paper-size maps
    # what decides a result: branch-and-bound nodes, the same count on any machine (docs/selection.md)
    max_nodes: int = MAX_NODES
    time_limit: float = 3600.0  # s: a safety stop only; a solve still running then fails (SolverTimeout)
    mip_rel_gap: float = 1e-4


@dataclass
class KCoverResult:
    points: np.ndarray  # selected point ids, sorted
    objective: float  # qᵀx + λ·1ᵀζ of ``points`` (over the images that see some point)
    bound: float  # the solver's certified lower bound on the optimum
    status: str  # one of STATUSES
    solver: str
    build_seconds: float
    solve_seconds: float
    info: dict = field(default_factory=dict)

    @property
    def gap(self):
        """Relative gap between the solution and the bound (0: proved optimal)."""
        return max(0.0, (self.objective - self.bound) / max(abs(self.objective), 1e-9))


def visibility_matrix(image, point, n_images, n_points):
    """Binary CSR (images × points) from (image, point) pairs; duplicates count once."""
    a = sp.csr_matrix(
        (np.ones(len(point), dtype=np.float64), (np.asarray(image), np.asarray(point))), shape=(n_images, n_points)
    )
    a.data[:] = 1.0  # duplicate pairs were summed
    return a


def binarized(a):
    """``a`` as a binary float CSR matrix: duplicates summed, then every nonzero made 1."""
    a = sp.csr_matrix(a, dtype=np.float64, copy=True)
    if not np.isfinite(a.data).all() or (a.data < 0).any():
        raise InputError("visibility", "holds a negative, NaN or infinite entry: expected 0/1 (or counts)")
    a.sum_duplicates()
    a.eliminate_zeros()
    a.data[:] = 1.0
    return a


def point_costs(a, weights=None):
    """q = max(w) − w: w the points' observation counts c (the paper's ILP) or given ``weights``."""
    w = np.asarray(a.sum(axis=0)).ravel() if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (a.shape[1],) or not np.isfinite(w).all():
        raise InputError("weights", f"need {a.shape[1]} finite weights, one per point (got shape {w.shape})")
    return w.max() - w


def objective(a, x_points, conf: KCoverConfig, weights=None):
    """qᵀx + λ·Σ max(0, b − A x) of a selection, over the images that see some point."""
    a = binarized(a)
    q = point_costs(a, weights)
    x = np.zeros(a.shape[1])
    x[x_points] = 1.0
    covered = a @ x
    seen = np.diff(a.indptr) > 0
    return float(q @ x + conf.slack_weight * np.maximum(0.0, conf.b - covered[seen]).sum())


def _check(a, n_desired, conf):
    n_m, n_p = a.shape
    if n_p == 0 or a.nnz == 0:
        raise InputError("visibility", "the map has no visible points: nothing to select")
    if not 0 < n_desired <= n_p:
        raise InputError("--n-desired", f"{n_desired} is not in 1..{n_p} (the number of points)")
    if conf.b <= 0:
        raise InputError("--b", f"must be positive (got {conf.b})")
    if conf.slack_weight <= 0:
        raise InputError("--slack-weight", f"must be positive (got {conf.slack_weight})")
    if conf.solver not in SOLVERS:
        raise InputError("--solver", f"{conf.solver!r}: choose from {SOLVERS}")
    if conf.time_limit <= 0:
        raise InputError("--time-limit", f"must be positive (got {conf.time_limit})")
    if conf.max_nodes < 0:
        raise InputError("--max-nodes", f"must be 0 or more (got {conf.max_nodes})")


def solve(a, n_desired, conf: KCoverConfig = None, weights=None) -> KCoverResult:
    """Select ``n_desired`` points of the visibility matrix ``a`` (images × points): any nonzero
    entry means "the image sees the point" (a count matrix is binarized, as c counts images).
    ``weights``: per point, in place of c in q = max − c (a GNN's scores: selection rule ``cover``)."""
    conf = conf or KCoverConfig()
    a = binarized(a)
    _check(a, n_desired, conf)
    seen = np.diff(a.indptr) > 0
    dropped = int((~seen).sum())
    if dropped:
        logger.info("K-Cover: %d image(s) see no point; dropped (each adds the constant λ·b)", dropped)
    a = a[seen]
    q = point_costs(a, weights)
    solver = {"cbc": _solve_cbc, "highs": _solve_highs, "lp-round": _solve_lp_round}[conf.solver]
    res = solver(a, q, n_desired, conf)
    res.objective = objective(a, res.points, conf, weights)  # recomputed: the same for every solver
    res.bound = min(res.bound, res.objective)
    res.info.update(n_images=int(a.shape[0]), n_points=int(a.shape[1]), n_images_without_points=dropped)
    res.info.update(b=conf.b, slack_weight=conf.slack_weight, max_nodes=conf.max_nodes, mip_rel_gap=conf.mip_rel_gap)
    return res


def _stacked(a, n_desired, conf):
    """[[A, I], [1ᵀ, 0]] with row bounds: coverage rows ≥ b, the cardinality row = n_desired."""
    n_m, n_p = a.shape
    top = sp.hstack([a, sp.identity(n_m, format="csr")])
    card = sp.hstack([sp.csr_matrix(np.ones((1, n_p))), sp.csr_matrix((1, n_m))])
    mat = sp.vstack([top, card]).tocsc()
    row_lower = np.r_[np.full(n_m, float(conf.b)), float(n_desired)]
    row_upper = np.r_[np.full(n_m, np.inf), float(n_desired)]
    return mat, row_lower, row_upper


def _quiet_highs():
    """A ``highspy.Highs``, without the banner its constructor prints to stdout (which is ours)."""
    import highspy

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            return highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _highs_model(a, q, n_desired, conf, integer):
    import highspy

    n_m, n_p = a.shape
    mat, row_lower, row_upper = _stacked(a, n_desired, conf)
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = n_p + n_m, n_m + 1
    lp.col_cost_ = np.r_[q, np.full(n_m, conf.slack_weight)]
    lp.col_lower_ = np.zeros(n_p + n_m)
    lp.col_upper_ = np.r_[np.ones(n_p), np.full(n_m, float(conf.b))]
    lp.row_lower_, lp.row_upper_ = row_lower, row_upper
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_, lp.a_matrix_.index_, lp.a_matrix_.value_ = mat.indptr, mat.indices, mat.data
    if integer:
        kinds = [highspy.HighsVarType.kInteger] * n_p + [highspy.HighsVarType.kContinuous] * n_m
        lp.integrality_ = kinds
    h = _quiet_highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("time_limit", float(conf.time_limit))  # the safety stop (SolverTimeout)
    h.setOptionValue("mip_max_nodes", int(conf.max_nodes))
    h.setOptionValue("mip_rel_gap", float(conf.mip_rel_gap))
    h.setOptionValue("threads", 1)
    h.setOptionValue("random_seed", 0)
    h.passModel(lp)
    return h


def _run_highs(a, q, n_desired, conf, integer):
    """(solved Highs, build seconds, solve seconds); a run stopped by the clock fails."""
    import highspy

    t0 = time.perf_counter()
    h = _highs_model(a, q, n_desired, conf, integer)
    t1 = time.perf_counter()
    h.run()
    if h.getModelStatus() == highspy.HighsModelStatus.kTimeLimit:
        raise SolverTimeout("HiGHS", conf.time_limit)
    return h, t1 - t0, time.perf_counter() - t1


def _solve_highs(a, q, n_desired, conf):
    import highspy

    h, build_s, solve_s = _run_highs(a, q, n_desired, conf, integer=True)
    status = h.getModelStatus()
    info = h.getInfo()
    if info.primal_solution_status != highspy.SolutionStatus.kSolutionStatusFeasible.value:
        raise NoSolution(f"HiGHS found no feasible selection in {conf.max_nodes} nodes ({status})", build_s, solve_s)
    x = np.asarray(h.getSolution().col_value)[: a.shape[1]]
    points = np.sort(np.argsort(-x, kind="stable")[:n_desired])
    optimal = status == highspy.HighsModelStatus.kOptimal
    return KCoverResult(
        points, float(info.objective_function_value), float(info.mip_dual_bound),
        "optimal" if optimal else "node limit", "highs", build_s, solve_s,
        {"solver_status": h.modelStatusToString(status), "solver_gap": float(info.mip_gap),
         "nodes": int(info.mip_node_count)},
    )  # fmt: skip


def _solve_lp_round(a, q, n_desired, conf):
    import highspy

    h, build_s, solve_s = _run_highs(a, q, n_desired, conf, integer=False)
    status = h.getModelStatus()
    if status != highspy.HighsModelStatus.kOptimal:
        raise NoSolution(f"HiGHS did not solve the LP relaxation ({h.modelStatusToString(status)})", build_s, solve_s)
    x = np.asarray(h.getSolution().col_value)[: a.shape[1]]
    # the LP optimum is integral but for a few points (at most one per tight row): keep the
    # largest values, ties to the most observed point
    order = np.lexsort((q, -np.round(x, 9)))
    points = np.sort(order[:n_desired])
    fractional = int(((x > 1e-6) & (x < 1 - 1e-6)).sum())
    bound = float(h.getInfo().objective_function_value)
    return KCoverResult(points, np.nan, bound, "lp-rounded", "lp-round", build_s, solve_s, {"n_fractional": fractional})


def _cbc_problem(a, q, n_desired, conf):
    import pulp

    n_m, n_p = a.shape
    prob = pulp.LpProblem("kcover", pulp.LpMinimize)
    x = prob.add_variable_matrix("x", range(n_p), cat=pulp.LpBinary)
    z = prob.add_variable_matrix("z", range(n_m), lowBound=0, upBound=conf.b)
    prob += pulp.LpAffineExpression(list(zip(x, q.tolist())) + [(v, conf.slack_weight) for v in z])
    # one expression per image from its CSR row: PuLP has no matrix interface, so the nonzeros
    # are handed over row by row (LpAffineExpression takes the (variable, 1) pairs at once)
    indptr, indices = a.indptr, a.indices
    for j in range(n_m):
        terms = [(x[i], 1) for i in indices[indptr[j] : indptr[j + 1]].tolist()]
        prob += pulp.LpConstraint(pulp.LpAffineExpression(terms + [(z[j], 1)]), pulp.LpConstraintGE, f"c{j}", conf.b)
    prob += pulp.LpConstraint(pulp.LpAffineExpression([(v, 1) for v in x]), pulp.LpConstraintEQ, "card", n_desired)
    return prob, x


def run_cbc(args, log, seconds):
    """CBC as our child: killed (and waited for) if we are interrupted or the safety stop passes."""
    with open(log, "w") as out:
        proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            proc.wait(timeout=seconds)
        except subprocess.TimeoutExpired:
            raise SolverTimeout("CBC", seconds)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return proc.returncode


def _solve_cbc(a, q, n_desired, conf):
    import pulp

    t0 = time.perf_counter()
    prob, x = _cbc_problem(a, q, n_desired, conf)
    t1 = time.perf_counter()
    # the CBC binary bundled with PuLP, on one thread (CBC's default; no -sec: its heuristics
    # would then budget by the clock), stopped at max_nodes; PuLP writes the MPS file and reads
    # the solution, but the process is ours (PuLP's own call leaves it running on SIGTERM)
    cmd = pulp.COIN_CMD(path=pulp.PULP_CBC_CMD.pulp_cbc_path, msg=False)
    with tempfile.TemporaryDirectory(prefix="dglmapsparse-cbc-") as tmp:
        mps, sol, log = (str(Path(tmp) / f"kcover.{ext}") for ext in ("mps", "sol", "log"))
        try:
            variables, variable_names, constraint_names, _ = prob.writeMPS(mps, rename=1)
        except pulp.PulpError as e:  # not a traceback: one line, as every failure
            raise SolverFailed(f"PuLP could not write the model for CBC ({e})") from e
        args = [cmd.path, mps, "-ratio", repr(conf.mip_rel_gap), "-maxNodes", str(conf.max_nodes), "-solve",
                "-printingOptions", "all", "-solution", sol]  # fmt: skip
        code = run_cbc(args, log, conf.time_limit)
        text = Path(log).read_text(errors="replace")
        if code != 0 or not Path(sol).is_file():
            last = next((line for line in reversed(text.splitlines()) if line.strip()), "no output")
            raise SolverFailed(f"CBC exited {code} without a solution ({last.strip()})")
        try:
            status, values, *_, sol_status = cmd.readsol_MPS(sol, prob, variables, variable_names, constraint_names)
        except (pulp.PulpError, ValueError, IndexError) as e:
            raise SolverFailed(f"CBC's solution file could not be read ({type(e).__name__}: {e})") from e
    t2 = time.perf_counter()
    prob.assignVarsVals(values)
    prob.assignStatus(status, sol_status)
    chosen = np.array([v.varValue if v.varValue is not None else 0.0 for v in x])
    # sol_status 1: proved optimal, 2: an integer solution, stopped before the proof
    if prob.sol_status not in (pulp.LpSolutionOptimal, pulp.LpSolutionIntegerFeasible):
        raise NoSolution(f"CBC found no feasible selection in {conf.max_nodes} nodes", t1 - t0, t2 - t1)
    points = np.sort(np.argsort(-chosen, kind="stable")[:n_desired])
    optimal = prob.sol_status == pulp.LpSolutionOptimal
    found = re.search(r"Lower bound:\s+([-\d.eE+]+)", text)
    bound = float(found.group(1)) if found else (pulp.value(prob.objective) if optimal else -np.inf)
    nodes = re.search(r"Enumerated nodes:\s+(\d+)", text)
    info = {"solver_status": pulp.LpStatus[prob.status], "nodes": int(nodes.group(1)) if nodes else None}
    return KCoverResult(
        points, float(pulp.value(prob.objective)), bound, "optimal" if optimal else "node limit", "cbc",
        t1 - t0, t2 - t1, info,
    )  # fmt: skip
