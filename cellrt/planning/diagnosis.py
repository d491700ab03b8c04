"""Why there is no plan: the minimal sets of constraint groups that admit no toolpath, in words.

An infeasible plan is an error that names the constraints that conflict (and the plan keys behind
them), never a fallback toolpath. The checks are small linear programs on one move's coefficients,
run only on the failure path and once at construction (an envelope that cannot hold z(0) = 0).
Mixed into the problem (`problem._Problem`), whose limits it reads.
"""

from __future__ import annotations

import itertools

import numpy as np

from cellrt.planning.errors import BOX, CHANGE, ENVELOPE, G2, H2, MpcError, MpcInfeasible


class Diagnosis:
    """The diagnosis of an infeasible plan, on the problem's limits (set by `_Problem`)."""

    p: int
    c1: np.ndarray
    ones: np.ndarray
    basis: np.ndarray
    y_mm: np.ndarray
    z_min: np.ndarray
    z_max: np.ndarray
    c_min: np.ndarray
    c_max: np.ndarray
    margin: float | None
    max_change: np.ndarray | None
    has_box: bool

    def _groups(self, first: bool, z_prev: np.ndarray | None) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Each constraint group of one move as lo <= G c <= hi (an equality has lo = hi)."""
        groups = {H2: (self.c1[None, :], np.zeros(1), np.zeros(1)),
                  ENVELOPE: (self.basis, self.z_min, self.z_max)}
        if self.margin is not None:
            groups[G2] = (self.ones[None, :], np.array([-np.inf]), np.array([-self.margin]))
        if self.has_box:
            groups[BOX] = (np.eye(self.p), self.c_min, self.c_max)
        if first and z_prev is not None:
            assert self.max_change is not None
            groups[CHANGE] = (self.basis, z_prev - self.max_change, z_prev + self.max_change)
        return groups

    @staticmethod
    def _feasible(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], p: int) -> bool:
        from scipy.optimize import linprog  # only on the failure path and at construction

        g = np.vstack([pt[0] for pt in parts])
        lo = np.concatenate([pt[1] for pt in parts])
        hi = np.concatenate([pt[2] for pt in parts])
        if (lo > hi).any():
            return False
        eq = lo == hi
        up = ~eq & np.isfinite(hi)
        dn = ~eq & np.isfinite(lo)
        a_ub = np.vstack([g[up], -g[dn]])
        b_ub = np.concatenate([hi[up], -lo[dn]])
        res = linprog(
            np.zeros(p),
            A_ub=a_ub if a_ub.size else None,
            b_ub=b_ub if a_ub.size else None,
            A_eq=g[eq] if eq.any() else None,
            b_eq=lo[eq] if eq.any() else None,
            bounds=[(None, None)] * p,
            method="highs",
        )
        return res.status != 2  # 2 = infeasible; 0 = a point was found

    def conflicts(self, first: bool, z_prev: np.ndarray | None) -> list[tuple[str, ...]]:
        """Minimal sets of constraint groups (on one move) that admit no coefficients."""
        groups = self._groups(first, z_prev)
        names = list(groups)
        if self._feasible(list(groups.values()), self.p):
            return []
        found: list[tuple[str, ...]] = []
        for size in range(1, len(names) + 1):
            for subset in itertools.combinations(names, size):
                if any(set(f) <= set(subset) for f in found):
                    continue  # not minimal
                if not self._feasible([groups[s] for s in subset], self.p):
                    found.append(subset)
        return found

    def _detail(self, subset: tuple[str, ...], z_prev: np.ndarray | None) -> str:
        """A pointwise explanation for the conflicts that have one; '' otherwise."""
        s = set(subset)
        y = self.y_mm
        if s == {ENVELOPE}:
            i = int(np.argmax(self.z_min > self.z_max))
            return f"z_min {self.z_min[i]:g} > z_max {self.z_max[i]:g} mm at y = {y[i]:g} mm"
        if s == {ENVELOPE, H2}:
            return f"at y = 0 mm the envelope [{self.z_min[0]:g}, {self.z_max[0]:g}] mm excludes z = 0"
        if s == {ENVELOPE, G2}:
            return (f"at y = {y[-1]:g} mm the envelope's lower bound {self.z_min[-1]:g} mm is above the "
                    f"end limit -{self.margin:g} mm")
        if z_prev is not None and self.max_change is not None:
            lo, hi = z_prev - self.max_change, z_prev + self.max_change
            if s == {CHANGE, H2}:
                return (f"the previous toolpath starts at {z_prev[0]:g} mm, more than "
                        f"{self.max_change[0]:g} mm from z = 0")
            if s == {CHANGE, G2}:
                return f"the previous toolpath ends at {z_prev[-1]:g} mm; -{self.margin:g} mm is out of reach"
            if s == {CHANGE, ENVELOPE}:
                bad = np.flatnonzero((lo > self.z_max) | (hi < self.z_min))
                if bad.size:
                    i = int(bad[0])
                    return (f"at y = {y[i]:g} mm the previous toolpath {z_prev[i]:g} mm +- "
                            f"{self.max_change[i]:g} mm misses the envelope [{self.z_min[i]:g}, "
                            f"{self.z_max[i]:g}] mm")
        return ""

    def diagnose(self, z_prev: np.ndarray | None) -> tuple[list[tuple[str, ...]], str]:
        """(minimal conflicting group sets, one-line explanation); empty when every move is feasible.

        Without a change bound all moves share one polytope; with one, the first move has its own."""
        if z_prev is not None:
            checks = [(True, "first move")] + ([(False, "later moves")] if self.n > 1 else [])
        else:
            checks = [(False, "every move")]
        pieces: list[str] = []
        found: list[tuple[str, ...]] = []
        for first, label in checks:
            for subset in self.conflicts(first, z_prev):
                if subset in found:
                    continue
                found.append(subset)
                detail = self._detail(subset, z_prev)
                what = " conflicts with ".join(subset) if len(subset) > 1 else f"{subset[0]} is empty"
                pieces.append(f"{label}: {what}" + (f" ({detail})" if detail else ""))
        return found, "; ".join(pieces)

    def raise_if_infeasible(self, z_prev: np.ndarray | None, status: str = "infeasible") -> None:
        found, text = self.diagnose(z_prev)
        if found:
            flat = tuple(sorted({g for s in found for g in s}))
            raise MpcInfeasible(f"MPC infeasible: {text}", status=status, conflicts=flat)

    def fail(self, status: str, iterations: int, z_prev: np.ndarray | None) -> None:
        """The solver gave no solution: name the conflict if there is one, else say it did not converge."""
        self.raise_if_infeasible(z_prev, status)
        raise MpcError(
            f"MPC did not converge: OSQP status '{status}' after {iterations} iterations "
            "(every constraint group is feasible; the problem may be badly scaled)",
            status=status,
        )

    # -- results -------------------------------------------------------------------------------------
