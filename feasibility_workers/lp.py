"""Small LPs for the TFM's stages (the certificate's path and force LPs, the hop bound): HiGHS through CasADi's
`conic`, fed sparse.

The stages build their constraint matrices densely in numpy, but most entries are structural zeros (a path LP:
1,180 of 19,118). Handing HiGHS the dense matrix cost ~4 ms per path LP; the same LP given sparse, without
presolve (which only costs time on LPs this small), ~1.4 ms, with the same optimal cost. A solver is built per
sparsity pattern and cached. The pattern is the matrix's nonzeros unless the caller names its structural one
(`pattern`): entries that vanish for some values only (at zero attitude, say) would otherwise give a pattern, and
a solver build (~0.2 ms and a slower first solve), per request."""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass
class LPSolution:
    """What one `SparseLP` call returns (copies: the solver's buffers are reused)."""

    x: np.ndarray
    cost: float
    lam_a: np.ndarray
    """Multipliers of the rows (CasADi's sign convention)."""


class _Solver:
    """One CasADi conic per sparsity pattern, called through its buffer interface: the arguments are written into
    numpy arrays CasADi reads in place, which saves the DM conversions of a plain call (0.4–0.7 ms per LP on
    recorded path LPs, as much as a "path" LP's solve)."""

    def __init__(self, name: str, shape: tuple[int, int], mask_t: np.ndarray):
        cols, rows = np.nonzero(mask_t)  # row-major over Aᵀ: A's column-major order, as CasADi stores it
        sparsity = ca.Sparsity.triplet(shape[0], shape[1], rows.tolist(), cols.tolist())
        self.function = ca.conic(name, "highs", {"a": sparsity}, OPTIONS)
        self.index = np.flatnonzero(mask_t.ravel())  # the pattern's positions in Aᵀ's row-major values
        f = self.function
        self.args = [np.zeros(f.sparsity_in(i).nnz()) for i in range(f.n_in())]
        self.res = [np.zeros(f.sparsity_out(i).nnz()) for i in range(f.n_out())]
        self.buffer, self.evaluate = f.buffer()
        for i, a in enumerate(self.args):
            self.buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self.buffer.set_res(i, memoryview(r))
        self.slot = {name: f.index_in(name) for name in ("g", "a", "lba", "uba", "lbx", "ubx")}
        self.out = {name: f.index_out(name) for name in ("x", "cost", "lam_a")}


class SparseLP:
    """min cᵀx s.t. lba ≤ A x ≤ uba, lbx ≤ x ≤ ubx, for dense numpy A. Not thread-safe."""

    def __init__(self, name: str):
        self.name = name
        self._solvers: dict[tuple, _Solver] = {}
        self.last: _Solver | None = None  # the solver of the last call

    def __call__(self, a: np.ndarray, pattern: np.ndarray | None = None, *, g, lba, uba, lbx, ubx) -> LPSolution:
        """The optimum (x, cost, lam_a) for matrix `a`; g, lba, uba, lbx, ubx: arrays or scalars (broadcast).
        `pattern` (bool, a's shape): the entries that may be nonzero, a's nonzeros if None; a nonzero outside it
        raises ValueError. Raises RuntimeError where CasADi finds the problem ill-posed (lba > uba, say)."""
        at = np.ascontiguousarray(a.T)
        mask = at != 0 if pattern is None else np.ascontiguousarray(pattern.T)
        key = (a.shape, mask.tobytes())
        solver = self._solvers.get(key)
        if solver is None:
            solver = _Solver(f"{self.name}{len(self._solvers)}", a.shape, mask)
            if len(self._solvers) >= MAX_PATTERNS:
                self._solvers.pop(next(iter(self._solvers)))
            self._solvers[key] = solver
        values = at.ravel()[solver.index]
        if pattern is not None and np.count_nonzero(values) != np.count_nonzero(at):
            raise ValueError(f"{self.name}: the matrix has nonzeros outside the pattern")
        args, slot = solver.args, solver.slot
        args[slot["a"]][:] = values
        for name, value in (("g", g), ("lba", lba), ("uba", uba), ("lbx", lbx), ("ubx", ubx)):
            args[slot[name]][:] = value
        self.last = solver
        solver.evaluate()
        res, out = solver.res, solver.out
        return LPSolution(res[out["x"]].copy(), float(res[out["cost"]][0]), res[out["lam_a"]].copy())

    def succeeded(self) -> bool:
        """Whether the last call's solver reported an optimum (its stats cost ~0.06 ms: asked only where needed)."""
        return self.last is not None and bool(self.last.buffer.stats().get("success", False))
