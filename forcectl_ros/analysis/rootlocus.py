"""
Root locus of the force loop over a gain on the whole controller (Pade delay).

The paper's Fig. 15 draws the locus of ``1 + k L(s) = 0`` with the delay
replaced by a second-order Pade approximation.  The closed-loop poles are the
roots of ``den(s) + k num(s)``; :func:`damping_gain` finds with brentq the
multiplier ``k`` at which the dominant complex pair (the complex pair closest to
the imaginary axis) has damping ``zeta``, and the critical ``k`` at which a
pole reaches the imaginary axis.  (python-control's ``rootlocus_pid_designer``
is not used: it builds a different loop.)
"""

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from ..base.errors import ParameterError
from .model import delay_free_polynomials

__all__ = [
    'RootLocusResult',
    'RootLocus',
    'pade_loop_polynomials',
    'closed_loop_poles',
    'dominant_damping',
    'damping_gain',
    'root_locus',
]

_IMAG_TOL = 1e-9


@dataclass(frozen=True)
class RootLocusResult:
    """
    Gains read off the root locus of ``1 + k L_pade(s)``.

    Attributes
    ----------
    gain : float
        Smallest multiplier ``k`` on the whole controller at which the dominant pair's
        damping passes ``zeta`` [-] (falling for P/PD, rising for a PID whose slow pair
        starts undamped at ``k -> 0``); ``nan`` if no ``k`` below the critical gain does.
    critical_gain : float
        Smallest ``k`` at which a closed-loop pole reaches the imaginary axis [-];
        ``inf`` if none.
    zeta : float
        The requested damping ratio [-].
    pade_order : int
        Order of the Pade approximation of the delay.
    poles : ndarray
        Closed-loop poles at ``gain`` [rad/s] (empty if ``gain`` is nan).
    dominant_poles : ndarray
        The dominant complex pair at ``gain`` [rad/s].
    critical_frequency : float
        Imaginary part of the crossing pole at ``critical_gain`` [rad/s].
    locus_gains : ndarray
        Gains of the sampled locus (for plots).
    locus_poles : ndarray
        Poles of the sampled locus, shape ``(len(locus_gains), order)``, one continuous
        branch per column.
    """

    gain: float
    critical_gain: float
    zeta: float
    pade_order: int
    poles: np.ndarray = field(repr=False)
    dominant_poles: np.ndarray
    critical_frequency: float
    locus_gains: np.ndarray = field(repr=False)
    locus_poles: np.ndarray = field(repr=False)


def pade_loop_polynomials(plant, gains, pade_order=2):
    """
    Return ``(num, den)`` of ``L(s)`` with a Pade delay, highest power first.

    The Pade coefficients are those of the paper (and of ``control.pade``):
    ``N_r(s) = sum_k (2r - k)! / (k! (r - k)!) (-s T)^k``, ``D_r`` with ``+s T``.
    """
    if not (isinstance(pade_order, (int, np.integer)) and pade_order >= 0):
        raise ParameterError('pade_order', f'must be an integer >= 0 (got {pade_order!r})')
    num, den = delay_free_polynomials(plant, gains)
    if pade_order and plant.delay > 0.0:
        r = int(pade_order)
        delay = plant.delay
        coefficients = [math.factorial(2 * r - k) / (math.factorial(k) * math.factorial(r - k))
                        for k in range(r + 1)]
        # highest power first
        p_num = np.array([c * (-delay) ** k for k, c in enumerate(coefficients)])[::-1]
        p_den = np.array([c * delay ** k for k, c in enumerate(coefficients)])[::-1]
        num = np.polymul(num, p_num)
        den = np.polymul(den, p_den)
    return num, den


def closed_loop_poles(num, den, gain):
    """Return the roots of ``den(s) + gain num(s)`` [rad/s]."""
    poly = np.polyadd(den, gain * np.asarray(num, dtype=float))
    return np.roots(poly)


def _dominant_pair(poles):
    complex_poles = poles[poles.imag > _IMAG_TOL * np.maximum(1.0, np.abs(poles))]
    if complex_poles.size == 0:
        return None
    best = complex_poles[np.argmax(complex_poles.real)]
    return np.array([best, np.conj(best)])


def dominant_damping(poles):
    """Return the damping ratio ``-Re p/|p|`` of the dominant complex pair (1 if none)."""
    pair = _dominant_pair(np.asarray(poles))
    if pair is None:
        return 1.0
    return float(-pair[0].real / abs(pair[0]))


@dataclass(frozen=True)
class RootLocus:
    """
    Sampled root locus of ``den(s) + k num(s) = 0``.

    Attributes
    ----------
    gains : ndarray
        Multipliers ``k`` on the whole controller, increasing, starting at 0.
    poles : ndarray
        Closed-loop poles [rad/s], shape ``(len(gains), order)``; each column is one
        continuous branch (poles matched to the nearest of the previous row).
    num, den : ndarray
        Polynomials of the Pade loop ``L(s) = num/den``.
    """

    gains: np.ndarray
    poles: np.ndarray = field(repr=False)
    num: np.ndarray = field(repr=False)
    den: np.ndarray = field(repr=False)

    def poles_at(self, k):
        """Return the closed-loop poles at multiplier ``k`` [rad/s]."""
        return closed_loop_poles(self.num, self.den, float(k))


def _branches(rows):
    """Reorder each row so that columns follow continuous branches."""
    from scipy.optimize import linear_sum_assignment

    ordered = [np.sort_complex(rows[0])]
    for row in rows[1:]:
        previous = ordered[-1]
        cost = np.abs(previous[:, None] - row[None, :])
        _, columns = linear_sum_assignment(cost)
        ordered.append(row[columns])
    return np.array(ordered)


def root_locus(plant, gains, pade_order=2, gains_values=None):
    """
    Return the root locus of ``1 + k L_pade(s)`` over multipliers ``k``.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
        The controller that ``k`` scales.
    pade_order : int
        Order of the Pade delay (the paper's Fig. 15 uses 2).
    gains_values : array_like, optional
        Multipliers to sample; default 0 then 600 log-spaced from 1e-3 to 1e2.

    Returns
    -------
    RootLocus
    """
    num, den = pade_loop_polynomials(plant, gains, pade_order)
    if gains_values is None:
        ks = np.concatenate(([0.0], np.logspace(-3.0, 2.0, 600)))
    else:
        ks = np.sort(np.asarray(gains_values, dtype=float).reshape(-1))
        if ks.size == 0 or not np.all(np.isfinite(ks)) or ks[0] < 0.0:
            raise ParameterError('gains_values', 'must be finite multipliers >= 0')
    rows = [closed_loop_poles(num, den, k) for k in ks]
    return RootLocus(gains=ks, poles=_branches(rows), num=num, den=den)


def damping_gain(plant, gains, zeta=0.7, pade_order=2, *, k_min=1e-4, k_max=1e4,
                 points=400):
    """
    Return the multiplier giving damping ``zeta`` and the critical multiplier.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
        The controller the multiplier ``k`` scales (all three gains).
    zeta : float
        Damping ratio of the dominant complex pair, in (0, 1).
    pade_order : int
        Order of the Pade approximation of the delay (the paper uses 2).
    k_min, k_max : float
        Range of ``k`` scanned (log-spaced) before the brentq refinement.
    points : int
        Scan points.

    Returns
    -------
    RootLocusResult
        With the PD of Table 1: ``gain`` about 0.231 for ``zeta = 0.7`` and
        ``critical_gain`` about 3.6.
    """
    if not (math.isfinite(zeta) and 0.0 < zeta < 1.0):
        raise ParameterError('zeta', f'must be in (0, 1) (got {zeta!r})')
    num, den = pade_loop_polynomials(plant, gains, pade_order)
    ks = np.logspace(math.log10(k_min), math.log10(k_max), int(points))
    poles = [closed_loop_poles(num, den, k) for k in ks]
    real_max = np.array([p.real.max() for p in poles])
    damping = np.array([dominant_damping(p) for p in poles])

    critical, critical_w = math.inf, math.nan
    unstable = np.nonzero(real_max >= 0.0)[0]
    if unstable.size and unstable[0] > 0:
        i = unstable[0]
        critical = brentq(lambda k: closed_loop_poles(num, den, k).real.max(),
                          ks[i - 1], ks[i], xtol=1e-14, rtol=1e-12)
        at = closed_loop_poles(num, den, critical)
        critical_w = float(abs(at[np.argmax(at.real)].imag))
    elif unstable.size:
        critical = ks[0]

    gain, pole_set, pair = math.nan, np.array([]), np.array([])

    def offset(k):
        return dominant_damping(closed_loop_poles(num, den, k)) - zeta

    excess = damping - zeta
    for i in np.nonzero((np.sign(excess[:-1]) != np.sign(excess[1:]))
                        & (ks[1:] < critical))[0]:
        k = brentq(offset, ks[i], ks[i + 1], xtol=1e-14, rtol=1e-12)
        if abs(offset(k)) < 1e-6:  # a real crossing, not a switch of the dominant pair
            gain = k
            pole_set = closed_loop_poles(num, den, gain)
            pair = _dominant_pair(pole_set)
            break
    locus = _branches(poles)
    return RootLocusResult(gain=float(gain), critical_gain=float(critical), zeta=float(zeta),
                           pade_order=int(pade_order), poles=pole_set,
                           dominant_poles=pair if pair is not None else np.array([]),
                           critical_frequency=critical_w, locus_gains=ks, locus_poles=locus)
