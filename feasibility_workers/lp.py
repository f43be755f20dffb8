"""Small LPs for the TFM's stages (the certificate's path and force LPs, the hop bound): HiGHS through CasADi's
`conic`, fed sparse.

The stages build their constraint matrices densely in numpy, but most entries are structural zeros (a path LP:
1,180 of 19,118). Handing HiGHS the dense matrix cost ~4 ms per path LP; the same LP given sparse, without
presolve (which only costs time on LPs this small), ~1.4 ms, with the same optimal cost. A solver is built per
sparsity pattern and cached. The pattern is the matrix's nonzeros unless the caller names its structural one
(`pattern`): entries that vanish for some values only (at zero attitude, say) would otherwise give a pattern, and
a solver build (~0.2 ms and a slower first solve), per request."""

from __future__ import annotations

import casadi as ca
import numpy as np

MAX_PATTERNS = 32
"""Solvers kept per `SparseLP`; beyond that the oldest is dropped (a pattern per request would mean the caller
builds matrices with value-dependent zeros at random, which none does)."""

OPTIONS = {"highs": {"output_flag": False, "presolve": "off", "simplex_scale_strategy": 0,
                     "simplex_dual_edge_weight_strategy": 0}, "error_on_fail": False}
"""HiGHS's dual simplex without presolve or scaling, with Dantzig pricing: on recorded dynamic-regime path LPs
(60 requests, each LP solved by each setting in one run) 0.88 / 1.79 / 3.66 ms per "path" / "tilt" / "torque" LP
against 0.98 / 1.72 / 5.04 ms with HiGHS's default pricing, the same optimal costs; interior point: 5.9 / 8.4 /
17.3 ms."""


class SparseLP:
    """min cᵀx s.t. lba ≤ A x ≤ uba, lbx ≤ x ≤ ubx, for dense numpy A. Not thread-safe."""

    def __init__(self, name: str):
        self.name = name
        self._solvers: dict[tuple, ca.Function] = {}
        self.last = None  # the solver of the last call

    def __call__(self, a: np.ndarray, pattern: np.ndarray | None = None, **kwargs) -> dict:
        """The conic's result (x, cost, lam_a, lam_x) for matrix `a` and the other arguments (g, lba, uba, lbx,
        ubx) as CasADi's conic takes them. `pattern` (bool, a's shape): the entries that may be nonzero, a's
        nonzeros if None; a nonzero outside it raises ValueError."""
        at = np.ascontiguousarray(a.T)
        mask = at != 0 if pattern is None else np.ascontiguousarray(pattern.T)
        if pattern is not None and np.any(at[~mask]):
            raise ValueError(f"{self.name}: the matrix has nonzeros outside the pattern")
        key = (a.shape, mask.tobytes())
        solver = self._solvers.get(key)
        if solver is None:
            cols, rows = np.nonzero(mask)  # row-major over Aᵀ: A's column-major order, as CasADi stores it
            sparsity = ca.Sparsity.triplet(a.shape[0], a.shape[1], rows.tolist(), cols.tolist())
            solver = ca.conic(f"{self.name}{len(self._solvers)}", "highs", {"a": sparsity}, OPTIONS)
            if len(self._solvers) >= MAX_PATTERNS:
                self._solvers.pop(next(iter(self._solvers)))
            self._solvers[key] = solver
        self.last = solver
        return solver(a=ca.DM(solver.sparsity_in("a"), at[mask]), **kwargs)

    def succeeded(self) -> bool:
        """Whether the last call's solver reported success (its stats cost ~0.2 ms: asked only where needed)."""
        return self.last is not None and bool(self.last.stats().get("success", False))
