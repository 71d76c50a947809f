"""Which kinematic parameters a data set determines: the identifiable subset and its gauge.

Robot calibration's standard answer (Hollerbach & Wampler's survey; QR-based identifiable parameter
sets): scale the parameters by their prior sigmas, take the information the data gives them with every
other unknown (hand-eye, target pose, flange poses, intrinsics) marginalized, and run QR with column
pivoting on its square root, here as the same greedy pivoting on the information itself (pivoted
Cholesky: the squared partial column norms QR pivots on are these Schur complements' diagonals). Pivots
come out in order of how much each parameter adds beyond those before it; the first ones whose added
information clears a threshold are the identifiable set. Every
other parameter is fixed at its nominal value (the gauge), and the selected parameter it is confounded
with carries the combination: of three parallel joints only ``d_2 + d_3 + d_4`` is seen, and ``d_2``
(the first pivot of the three) carries it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eyesync.factors.gaussian import others



@dataclass(frozen=True)
class Identifiability:
    """The outcome of ``identifiable_subset``.

    Attributes
    ----------
    selected : tuple of int
        Indices (into ``names``) of the identifiable parameters, ascending.
    names : tuple of str
        Per selected parameter, the combination it estimates, e.g. ``"d_2+d_3+d_4"``.
    gauge : dict
        Per candidate left out: why (``"carried by d_2"``, or ``"not seen: ..."``).
    added_information : ndarray, shape (m,)
        Per parameter (in ``names`` order), its scaled information beyond the pivots before it.
    """

    selected: tuple[int, ...]
    names: tuple[str, ...]
    gauge: dict
    added_information: np.ndarray


def data_information(posterior_cov: np.ndarray, prior_sigma: np.ndarray) -> np.ndarray:
    """The data's information on the parameters in prior-sigma units, the rest marginalized.

    ``inv(D^-1 C D^-1) - I`` for the posterior covariance ``C`` (m, m) of a fit with independent priors
    of 1-sigma ``D = diag(prior_sigma)`` on these parameters: the posterior information less the prior's.
    Eigenvalue 0: the data says nothing in that direction; 3: it halves the prior sigma.
    """
    d = 1.0 / np.asarray(prior_sigma, dtype=float)
    S = posterior_cov * np.outer(d, d)
    F = np.linalg.inv(0.5 * (S + S.T)) - np.eye(len(d))
    return 0.5 * (F + F.T)


def identifiable_subset(F: np.ndarray, names: tuple[str, ...], prior_sigma: np.ndarray,
                        min_information: float = 3.0, combination_tol: float = 0.05) -> Identifiability:
    """Pivoted QR on the square root of the scaled data information ``F`` (m, m) (``greedy_pivots``).

    Parameters
    ----------
    F : ndarray, shape (m, m)
        ``data_information`` of the candidates.
    names : tuple of str
        The parameter of each row of ``F`` (``Robot.param_names``), e.g. ``"d_2"``.
    prior_sigma : ndarray, shape (m,)
        Their prior 1-sigma (m or rad), to state combinations in physical units.
    min_information : float
        A pivot is identifiable when it adds at least this much scaled information (3: the data at
        least halves its prior sigma, the project's "determined" rule).
    combination_tol : float
        Coefficients below this (in physical units per unit) are left out of a combination's name.
    """
    m = len(names)
    if m == 0:
        return Identifiability((), (), {}, np.zeros(0))
    piv, added = greedy_pivots(F)
    rank = int(np.sum(added[piv] >= min_information))
    sel = np.sort(piv[:rank])
    rest = others(sel, m)
    sig = np.asarray(prior_sigma, dtype=float)
    # What each selected parameter absorbs of a left-out one j: F_SS a = F_Sj (scaled), so that
    # moving u_j is, to the data, moving u_S by a u_j; in physical units p_k carries (a_kj s_k / s_j) p_j.
    coef = np.linalg.solve(F[np.ix_(sel, sel)], F[np.ix_(sel, rest)]) if rank else np.zeros((0, len(rest)))
    coef = coef * sig[sel][:, None] / sig[rest][None, :]
    terms = {int(k): [names[k]] for k in sel}
    gauge: dict[str, str] = {}
    for jj, j in enumerate(rest):
        name = names[j]
        if F[j, j] < min_information:
            gauge[name] = ("not seen by these data (the target pose or the hand-eye absorbs it, or the views "
                           "do not move it): held at the Setup's value")
            continue
        carriers = [(int(sel[kk]), coef[kk, jj]) for kk in range(rank) if abs(coef[kk, jj]) >= combination_tol]
        for k, a in carriers:
            terms[k].append(_term(a, name))
        gauge[name] = ("held at the Setup's value; the data see it only together with "
                       + ", ".join(names[k] for k, _ in carriers)
                       + (", which carries it" if len(carriers) == 1 else ", which carry it")
                       if carriers else "held at the Setup's value: confounded with the other unknowns")
    names = tuple("".join(terms[int(k)]) for k in sel)
    return Identifiability(tuple(int(k) for k in sel), names, gauge, added)


def greedy_pivots(F: np.ndarray, tie_rtol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Column-pivoted QR of a square root of the PSD ``F`` (m, m), by pivoted Cholesky of ``F``: the order
    of the pivots (m,) and what each parameter adds (m,), its Schur-complement diagonal given those before.

    Each step takes the largest remaining diagonal; within ``tie_rtol`` of it, the first such parameter (the
    d's of three parallel joints tie exactly in exact arithmetic: rounding must not choose among them).
    What is left once no diagonal is positive adds 0. In numpy: scipy's ``qr(pivoting=True)`` alone cost a
    board log's ``eyesync solve`` ~0.2 s of imports (scipy._lib's)."""
    S = 0.5 * (F + F.T)
    m = len(S)
    free, order, added = np.ones(m, bool), [], np.zeros(m)
    for _ in range(m):
        d = np.where(free, np.diag(S), -np.inf)
        top = d.max()
        if not top > 0.0:
            break
        k = int(np.flatnonzero(d >= top * (1.0 - tie_rtol))[0])
        order.append(k)
        added[k], free[k] = S[k, k], False
        col = S[:, k] / np.sqrt(S[k, k])
        S = S - np.outer(col, col)
    order += [int(j) for j in np.flatnonzero(free)]
    return np.array(order, dtype=int), added


def _term(a: float, name: str) -> str:
    if abs(a - 1.0) < 0.05:
        return f"+{name}"
    if abs(a + 1.0) < 0.05:
        return f"-{name}"
    return f"{a:+.3g}*{name}"
