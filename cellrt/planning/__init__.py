"""The planner: Koopman MPC for the toolpath (docs/method.md, the planner).

Modules: problem.py (the problem, its limits, weights and results, the constraint rows both forms
share), diagnosis.py (which constraints conflict when there is no plan), osqp_tools.py (OSQP's
settings and status), condensed.py (the production form, DAQP in front of OSQP), sparse.py (the
paper's form: the test oracle and the benchmark baseline).


The problem (the paper's, plus the physical limits it leaves implicit)
---------------------------------------------------------------------
Indexing. ``z_0`` is the lift of the *measured* shape, psi(x_measured): a constant, not a
decision variable. Move ``k`` (k = 0..N-1) is the toolpath of cycle k; its Chebyshev
coefficients ``c_k`` (mm, T0..T{p-1}) drive ``z_k`` to

    z_{k+1} = A z_k + B u~_k,      u~_k = c_k / u_scale   (elementwise; the twin's input scaling)

so ``z_1..z_N`` are predictions and the plan is ``c_0..c_{N-1}``; only ``c_0`` is applied
(receding horizon) and the problem is solved again after the next measured cycle.

    J = sum_{k=0}^{N-1} [(z_k - z_r)' Q (z_k - z_r) + u~_k' R u~_k] + (z_N - z_r)' Q_N (z_N - z_r)

with z_r = psi(target), Q = diag(1 x (d_z-4), 20, 10, 10, 1), Q_N = 0.1 Q, R = 1e-5 I (on the
model's input u~, as in the paper). The k = 0 state term is constant: it is part of the reported
objective and has no effect on the plan. Per move, on the coefficients in mm:

    h2      c1' c_k = 0,  c1 = T_n(-1) = (1, -1, 1, -1, 1)       the path starts at z = 0
    g2      1' c_k <= -margin   (T_n(1) = 1)                      the path ends below its start
    box     c_min <= c_k <= c_max                                 the paper's g1, here in mm
    envelope z_min(y) <= (basis() c_k)(y) <= z_max(y) at all 20 points of the toolpath grid
    change  |(basis() c_0)(y) - z_prev(y)| <= max_change at all 20 points, FIRST MOVE ONLY:
            it limits what the arm does next relative to what it did last cycle; later moves are
            re-planned against their own predecessor when they become the first move.

Exact h2 by elimination
-----------------------
c1[0] = T_0(-1) = 1, so h2 fixes c_k[0] = -c1[1:]' c_k[1:]: c_k = E w_k with w_k = c_k[1:] (mm) and
E = [-c1[1:]'; I_{p-1}]. c1' E = 0 with entries 0/+-1 only, so the start of every planned path is 0
to floating-point rounding (~1e-15 mm), whatever the solver's tolerance. The decision variables are
W = [w_0; ...; w_{N-1}] (N (p-1) = 24 at paper size).

Condensed form (states eliminated)
----------------------------------
Let G = diag(1/u_scale) E (p x m, m = p - 1) and M_j = A^j B G (d_z x m) for j = 0..N-1, made by
M_j = A M_{j-1}: N-1 products of A with m columns, never a dense power of A. The free response
f_k = A^k z_0 takes N mat-vecs. Then

    z_k = f_k + sum_{j=0}^{k-1} M_{k-1-j} w_j = f_k + Gamma_k W,   Gamma_k = [M_{k-1} ... M_0 0 ... 0]

    J(W) = W' H W + 2 g' W + const,
    H = sum_{k=1}^{N} Gamma_k' Q_k Gamma_k + blockdiag(G' R G, ..., G' R G)
    g = sum_{k=1}^{N} Gamma_k' Q_k (f_k - z_r),                Q_k = Q (k < N), Q_N (k = N).

Gamma_k' Q Gamma_k is the leading k x k block of Ms' Q Ms (Ms = [M_0 ... M_{N-1}]) with its block
order reversed, so H needs only two Gram products Ms' Q Ms and Ms' Q_N Ms (N m x N m); g needs
Ms' [Q (f_1 - z_r), ..., Q_N (f_N - z_r)] (N m x N). Q, Q_N, R are diagonal.

The QP is min 1/2 W' P W + q' W with P = 2H, q = 2g, and the constraint rows of each move mapped
through E (block diagonal, constant). When RLS changes B, only M, H change: ``set_b`` recomputes
them; when z_0 or z_r change, only q changes; the change bound moves the bounds.

Solvers. The condensed QP is small and dense (24 variables, 144 rows at paper size): the case
active-set methods are made for. The default, DAQP (a dual active-set solver), solves it exactly
(the KKT system of the optimal active set) in about 10-30 iterations, warm-started from the
previous plan's multipliers shifted by one move. Its answer is used only when `kkt_residual`
verifies it; otherwise (iteration limit, cycling, an infeasible problem, a failed check) the same
solve goes on OSQP, which also leads to the diagnosis below, and `MpcResult.fallback` says why.
`solver="osqp"` (plan: `[mpc] solver = "osqp"`) uses OSQP alone, the paper's solver. On OSQP, P is
stored as its full upper triangle so the sparsity pattern never changes (``update(Px=...)`` after
set_b), and each solve is warm-started from the previous plan shifted by one move.

Exactness on OSQP without a tight ADMM tolerance: OSQP's polish solves the KKT system of the active set
that ADMM suggests, which is exact once that set is right. Each solve runs ADMM to a loose tolerance,
polishes, and checks the KKT conditions itself (`kkt_residual`; sufficient for optimality of a
convex QP); only when they fail does ADMM go on, from where it stopped, to the next tolerance of
`DEFAULT_EPS_STAGES`. The last stage's answer is accepted as OSQP gives it, and
`MpcResult.kkt_residual` says how exact it is. Predicted physical shapes are y = C_out z + c0_out.

Rows that the elimination makes redundant are left out rather than duplicated (duplicate active
rows hurt OSQP's polish): the envelope at y = 0 (it is z = 0 by h2; checked by logic instead), and
g2, which is the same row as the envelope at y = 120 mm (T_n(1) = 1) and becomes its upper bound.

Infeasible or unsolved problems raise `MpcInfeasible` / `MpcError` naming the constraint groups that
conflict (found by small LP feasibility checks on one move's coefficients: with no state
constraints the QP is feasible exactly when each move's polytope is non-empty). There is no
fallback toolpath.

The paper's sparse form (states as variables) lives in `cellrt.planning.sparse` as the test oracle and
the benchmark's baseline.
"""


from cellrt.planning.condensed import DEFAULT_SOLVER, SOLVERS, CondensedMpc
from cellrt.planning.problem import (
    BOX,
    CHANGE,
    ENVELOPE,
    G2,
    H2,
    MpcError,
    MpcInfeasible,
    MpcLimits,
    MpcResult,
    MpcWeights,
    paper_weights,
    reduction_matrix,
)

__all__ = [
    "BOX", "CHANGE", "DEFAULT_SOLVER", "ENVELOPE", "G2", "H2", "SOLVERS", "CondensedMpc", "MpcError",
    "MpcInfeasible", "MpcLimits", "MpcResult", "MpcWeights", "paper_weights", "reduction_matrix",
]
