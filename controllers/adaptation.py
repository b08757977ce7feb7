"""The backstepping controller's estimator: least squares of the plant's scales and its load.

The plant is the controller's model with every inertia scaled by ``s_J``, the motor constant
(``k_m = k_E``) by ``s_k``, every friction (viscous and dry) by ``s_F``, and a constant link
torque ``L`` (N m, the FMU's ``M_ext``) added.  On the finite form of
:func:`dsd_fmu.dynamics.terms_nb` its acceleration is linear in four numbers::

    domega/dt = alpha w_u + beta w_e + gamma w_f + lam w_l + w_c

with the model's regressors per unit of its ``M``: ``w_u = K_Mb u / M`` (voltage), ``w_e =
-K_Mb k_E omega / M`` (back-EMF), ``w_f`` the friction, ``w_l = g / (K_G M)`` (a unit link
torque) and ``w_c`` the link coupling (known); ``alpha = s_k / s_J``, ``beta = s_k^2 / s_J``,
``gamma = s_F / s_J`` and ``lam = L / s_J``.  Integrated twice from the first reading (the
drive at rest there) the angle is linear in them too, ``phi - phi_0 - X_c = alpha X_u + beta
X_e + gamma X_f + lam X_l`` (``X`` the double integrals of the regressors along the estimate),
and the encoder measures it directly: no differentiated speed, so no Kalman lag in the
equation error.

:func:`adapt_step` solves that least-squares problem over every sample while the reference
moves, with a prior that pulls toward the model (``alpha = beta = gamma = 1``, ``lam = 0``),
and projects each estimate onto its box.  Why these choices, each in one line:

* **while the reference moves**: the dry friction then opposes the move's direction; at rest
  the stiction is set-valued and the equation says nothing;
* **the whole move, not a window**: at a constant voltage the voltage and a constant torque
  (friction, load) act alike and only a change of voltage (the bang-bang switch) tells
  them apart, so the estimate must see the switch;
* **a load of its own**: a torque that stays at rest is not a friction; without it a load
  ends as a friction or motor-constant error (tens of counts short on a fixed-ratio drive);
* **the prior** (:data:`ADAPT_PRIOR`): weak on the torque and back-EMF factors, strong on
  friction and load, so that before the switch an acceleration the model does not explain is
  read as a torque error: the reading that predicts the weaker braking when it is a deficit;
* **the least favourable of two readings** (:func:`_least_favourable`): the same least
  squares with the torque's and the load's weights swapped reads it as a load instead, the
  weaker braking when it is an excess; of the two the estimate is the one that brakes the
  weaker at the supply.  Before the switch the readings cannot tell the two apart, after it
  the data outweigh both priors;
* **the start angle known to its cell**: the first reading says only which cell the resting
  drive is in, so its offset from the cell centre is a fifth unknown with the readings' own
  variance as its prior (:data:`OFFSET_PRIOR`).  Taken as the centre, up to half a count
  sat in every equation while the first samples' regressors are a few milliradians: on the
  model's own plant it read as 1-2 % of back-EMF in the first 10 ms;
* **each sample's regressors by their mean and slope** (:func:`_integrate`): the double
  integral exact for an acceleration linear in time.

Once the reference rests the least squares stop (the equation says nothing about a stuck
drive) and the load alone moves on by the tuning function of adaptive backstepping
(:func:`rest_load_step`): with the load error ``lam - lam_hat`` the acceleration misses ``w_l
(lam - lam_hat)``, and ``V3 = V2 + (lam - lam_hat)^2 / (2 gamma_l)`` decreases as eq. 22's
``V2`` (``dV3/dt = -k1 e1^2 - kappa k2 z2^2``) under ``dlam_hat/dt = gamma_l kappa w_l z2``.
That is the integral action at rest: a load the move's estimate missed (a leg's weight that
changes with the angle, a step after the move's switch) or a stiction above the model's
leaves the drive short of the target with ``z2 = k1 e1``, and the load grows until the drive
reaches the target's cell, where it holds.

Examples
--------
>>> from dsd_fmu.params import nominal
>>> round(load_reference(nominal().vector()), 4)   # N m at the link that 1 V holds, at best
0.9685
"""

from __future__ import annotations

import math

import numba
import numpy as np

from dsd_fmu.dynamics import IDX, NPAR, terms_nb

__all__ = [
    "ADAPT_STATE",
    "N_ADAPT",
    "ADAPT_PRIOR",
    "ADAPT_BOUNDS",
    "LOAD",
    "OFFSET_PRIOR",
    "N_UNKNOWN",
    "adapt_step",
    "rest_load_step",
    "rest_load_gain",
    "load_reference",
    "reset_state",
]

_J_M, _K_E, _B_M = IDX["motor.J_M"], IDX["motor.k_E"], IDX["motor.b_M"]
_K_M, _R_M, _K_G = IDX["motor.k_m"], IDX["motor.R_M"], IDX["geometry.K_G"]
_J_1, _J_2 = IDX["link.regime1.J"], IDX["link.regime2.J"]  # then b, M_FR
#: Slot of the load estimate (N m at the link) in the controller's packed model: one past
#: the parameters, read by the law and its predictions as the model's ``m_ext``.
LOAD = NPAR

#: Layout of the estimator's state: per regressor (u: voltage, e: back-EMF, f: friction,
#: l: link load, c: link coupling) its single and double integral, the normal equations of the
#: five unknowns (upper triangle; the fifth is the start angle's offset), their right-hand
#: side, the start angle (its cell centre), the offset's estimate and the estimates.
ADAPT_STATE = (
    *("Vu", "Ve", "Vf", "Vl", "Vc"),
    *("Xu", "Xe", "Xf", "Xl", "Xc"),
    *("A11", "A12", "A13", "A14", "A15", "A22", "A23", "A24", "A25"),
    *("A33", "A34", "A35", "A44", "A45", "A55"),
    *("b1", "b2", "b3", "b4", "b5"),
    "phi0",
    "delta",
    *("alpha", "beta", "gamma", "lam"),
)
N_ADAPT = len(ADAPT_STATE)
N_UNKNOWN = 5  # alpha, beta, gamma, lam and the start angle's offset delta
# offsets of the normal equations, b, phi0, delta and the estimates (model.c repeats them)
_A, _B, _PHI0, _DELTA, _EST = 10, 25, 30, 31, 32
#: Prior weight of the start angle's offset (its variance over the readings' in the unit-weight
#: least squares): the drive rests somewhere in its first cell, uniformly, as every reading
#: sits somewhere in its cell, so the offset's variance is the readings' own, ``q^2/12``.
OFFSET_PRIOR = 1.0
#: Prior weights (rad^2) of the torque and back-EMF factors, of the friction factor and of
#: the load per (V of holding voltage)^2 (:func:`load_reference`): the estimate is the model's
#: until the regressors' double integrals reach a few milliradians (torque), a few tenths of
#: a radian (friction, load).
ADAPT_PRIOR = (1e-4, 1e-2, 1e-2)
#: Box of the factors (projection): each within a factor 4 of the model's.  The projection
#: holds only if the plant's factors are inside: inertia x[0.65, 1.35] and motor constant
#: x[0.8, 1.2] already make ``beta = s_k^2 / s_J`` 0.47-2.2 and dry friction x[0.4, 1.6]
#: ``gamma`` 0.30-2.5, outside the factor 2 this box was: a heavy, weak plant's estimate sat
#: on the bound, the look-ahead trusted its braking and the drive overshot 200 counts.  The
#: load is bounded by what the supply holds (``u_supply`` times :func:`load_reference`).
ADAPT_BOUNDS = (0.25, 4.0)


def _unit_torque_scan(P):
    """``(max |A(L=1) - A(0)|, max |A(L=1) - A(0)| / M)`` over the crank circle (721 angles):
    a unit link torque at the motor, and the acceleration it gives, where the ratio favours
    it most."""
    t_max = a_max = 0.0
    for x in np.linspace(0.0, 2.0 * math.pi * P[_K_G], 721):
        M, A0, _ = terms_nb(x, 0.0, 0.0, 0.0, P)
        t = abs(terms_nb(x, 0.0, 0.0, 1.0, P)[1] - A0)
        t_max, a_max = max(t_max, t), max(a_max, t / M)
    return t_max, a_max


def load_reference(P) -> float:
    """The link torque (N m) that 1 V holds where the drive's ratio favours it most:
    ``K_Mb / max |g / K_G|`` over the crank circle (a fixed ratio: ``K_Mb K_G K_D``).  The
    load's prior and bound are given in volts of holding voltage through it, so that they
    mean the same on any drive."""
    return float((P[_K_M] / P[_R_M]) / _unit_torque_scan(P)[0])


def rest_load_gain(P, k1, k2, kappa, corner=None) -> float:
    """``gamma_l`` of :func:`rest_load_step`: the integral's corner frequency (1/s) at the
    drive's best ratio equals ``corner`` (default ``k1``, the rate of the first backstepping
    stage: the load settles with the position error, not after it).  At rest the linear
    feedback is ``(1/kappa + k1 k2) e1`` in acceleration and the load adds ``w_l lam_hat``
    with ``dlam_hat/dt = gamma_l kappa w_l k1 e1``: the ratio of the two is the corner,
    ``gamma_l kappa w_l^2 k1 / (1/kappa + k1 k2)``, with ``w_l`` the largest over the crank
    circle (a fixed ratio: its one value)."""
    corner = k1 if corner is None else corner
    wl = _unit_torque_scan(P)[1]
    return float(corner * (1.0 / kappa + k1 * k2) / (kappa * k1 * wl * wl))


@numba.njit(cache=True)
def rest_load_step(S, P0, P, phi, om, e1, k1, kappa, gain, dt, e_rest, l_max):
    """One sample of the load's tuning function at rest: ``lam_hat += dt gain kappa w_l z2``,
    ``z2 = omega + k1 e1`` (the reference resting), ``w_l`` the model's regressor of a unit
    link torque at ``phi``; held while ``|e1| <= e_rest`` (the target's cell: without it the
    quantised reading dithers the load); projected onto ``+-l_max``.  Updates ``S`` and the
    load slot of ``P``."""
    if not (abs(e1) > e_rest):
        return
    M, A0, _ = terms_nb(phi, 0.0, 0.0, 0.0, P0)
    _, A1, _ = terms_nb(phi, 0.0, 0.0, 1.0, P0)
    z2 = om + k1 * e1
    la = _clip(S[_EST + 3] + dt * gain * kappa * ((A1 - A0) / M) * z2, -l_max, l_max)
    S[_EST + 3] = la
    al, be = S[_EST], S[_EST + 1]
    P[LOAD] = la * ((be / al) / al)


def reset_state(S):
    """The estimator's state before the first reading: zero sums, estimates at the model."""
    S[:] = 0.0
    S[_EST : _EST + 3] = 1.0


@numba.njit(cache=True)
def _clip(x, lo, hi):
    return lo if x < lo else (hi if x > hi else x)


@numba.njit(cache=True)
def _solve_spd(A, b):
    """``A x = b`` for a symmetric positive definite ``A`` (Cholesky, the loop order of
    controllers/fmu/model.c: the same bits)."""
    n = b.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = math.sqrt(s) if i == j else s / L[j, j]
    y = np.zeros(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@numba.njit(cache=True)
def _regressors(phi, om, u, P0, sgn):
    """``(w_u, w_e, w_f, w_l, w_c)`` of the model at ``(phi, om)`` under ``u``, the dry
    friction against the move's direction ``sgn``."""
    M, Ap, F = terms_nb(phi, om, 0.0, 0.0, P0)
    _, An, _ = terms_nb(phi, -om, 0.0, 0.0, P0)
    _, A1, _ = terms_nb(phi, 0.0, 0.0, 1.0, P0)
    _, A0, _ = terms_nb(phi, 0.0, 0.0, 0.0, P0)
    Kb = P0[_K_M] / P0[_R_M]
    ke = Kb * P0[_K_E]
    w = np.empty(5)
    w[0] = Kb * u / M
    w[1] = -ke * om / M
    w[2] = (0.5 * (Ap - An) + ke * om - F * sgn) / M
    w[3] = (A1 - A0) / M
    w[4] = 0.5 * (Ap + An) / M
    return w


@numba.njit(cache=True)
def adapt_step(S, P0, P, phi_prev, phi_now, om_prev, om_now, u_prev, z, dt, sgn, prior, lo, hi,
               l_max, d_max, u_brake):  # fmt: skip
    """One sample of the least-squares estimate; updates ``S`` and the adapted model ``P``.

    ``phi_prev, om_prev`` are the last estimate, ``phi_now, om_now`` this one, ``u_prev`` the
    voltage held over the sample, ``z`` this reading (cell centre), ``sgn`` the move's
    direction (the dry friction opposes it: the sign of a speed estimate near zero, at the
    start, would miss the friction the drive has).  Each regressor enters the double integral
    by its mean over the sample and its slope (the quadrature exact for an acceleration linear
    in time, :func:`_integrate`); the start angle's offset within its cell is a fifth unknown
    (prior :data:`OFFSET_PRIOR`), held in its cell: ``|delta| <= d_max``, half a count
    (:func:`_solve_offset_in_cell`).  ``prior`` holds the weights of the torque/back-EMF,
    friction and load (the last in rad^2 per (N m)^2) of the two readings
    (:func:`_least_favourable`: the one that brakes the weaker under ``u_brake``; 0: the
    first).  ``P`` becomes ``P0`` with ``J_M, J_1, J_2`` times ``s_J = beta / alpha^2``,
    ``k_m, k_E`` times ``s_k = beta / alpha``, the frictions times ``s_F = gamma s_J`` and the
    load slot :data:`LOAD` = ``lam s_J``."""
    _integrate(S, P0, phi_prev, phi_now, om_prev, om_now, u_prev, dt, sgn)
    y = z - S[_PHI0] - S[9]
    x = np.empty(N_UNKNOWN)
    for i in range(4):
        x[i] = S[5 + i]
    x[4] = 1.0  # the offset's regressor
    k = _A
    for i in range(N_UNKNOWN):
        S[_B + i] += x[i] * y
        for j in range(i, N_UNKNOWN):
            S[k] += x[i] * x[j]
            k += 1
    th = _least_favourable(S, P0, phi_now, om_now, sgn, prior, d_max, u_brake)
    S[_DELTA] = th[4]
    _set_estimates(S, P0, P, th, lo, hi, l_max)


@numba.njit(cache=True)
def _least_favourable(S, P0, phi, om, sgn, prior, d_max, u_brake):
    """The estimate of the two readings whose braking at ``(phi, om)`` under ``-sgn u_brake``
    is the weaker (``u_brake`` 0: the first alone).  ``prior[:3]`` are the first reading's
    weights (torque and back-EMF, friction, load: :data:`ADAPT_PRIOR`), ``prior[3:]`` the
    second's (the torque's and the load's swapped, each per its unit).

    Until the voltage changes an acceleration the model misses is a torque error or a
    constant torque alike (the fixed-ratio argument, docs/control.md), and only the prior
    chooses: read as a torque error an excess predicts a stronger braking, read as a load along
    the move a weaker one, and the other way round for a deficit.  The weaker is the reading
    the stopping look-ahead can still act on; once the switch is seen the data outweigh
    either prior and the two agree."""
    A, b = _normal_equations(S, prior[0], prior[1], prior[2])
    th = _solve_offset_in_cell(A, b, d_max)
    if not u_brake > 0.0:
        return th
    A, b = _normal_equations(S, prior[3], prior[4], prior[5])
    th2 = _solve_offset_in_cell(A, b, d_max)
    w = _regressors(phi, om, -sgn * u_brake, P0, sgn)
    a1 = a2 = 0.0
    for i in range(4):
        a1 += w[i] * th[i]
        a2 += w[i] * th2[i]
    return th2 if sgn * a2 > sgn * a1 else th


@numba.njit(cache=True)
def _integrate(S, P0, phi_prev, phi_now, om_prev, om_now, u, dt, sgn):
    """The regressors' single and double integrals over one sample under ``u``.

    The mean over the sample is the regressors at its middle angle with the mean speed, the
    angle's advance over it (exact for the back-EMF and viscous terms, linear in the speed;
    the mean of the two speed estimates missed the model's own drive by 3e-4 of each speed
    change, as the speed's curvature).  The double integral adds the slope's first moment,
    ``-(w(t_k) - w(t_{k-1})) dt^2 / 12``, with ``w`` at the two estimates: without it a
    piecewise-constant acceleration missed the angle by ``jerk dt^3 / 12`` a sample, which read
    as a percent of back-EMF in the first 10 ms."""
    w = _regressors(0.5 * (phi_prev + phi_now), (phi_now - phi_prev) / dt, u, P0, sgn)
    w0 = _regressors(phi_prev, om_prev, u, P0, sgn)
    w1 = _regressors(phi_now, om_now, u, P0, sgn)
    h2, h12 = 0.5 * dt * dt, dt * dt / 12.0
    for i in range(5):
        S[5 + i] += S[i] * dt + w[i] * h2 - (w1[i] - w0[i]) * h12
        S[i] += w[i] * dt


@numba.njit(cache=True)
def _normal_equations(S, pk, pf, pl):
    """``(A, b)`` of the five unknowns: the sums in ``S`` plus the prior (at the model, the
    offset at zero) of weights ``pk`` (torque and back-EMF), ``pf`` (friction), ``pl``
    (load)."""
    A = np.empty((N_UNKNOWN, N_UNKNOWN))
    k = _A
    for i in range(N_UNKNOWN):
        for j in range(i, N_UNKNOWN):
            A[i, j] = S[k]
            A[j, i] = S[k]
            k += 1
    b = np.empty(N_UNKNOWN)
    for i in range(N_UNKNOWN):
        b[i] = S[_B + i]
    pw = (pk, pk, pf, pl, OFFSET_PRIOR)
    for i in range(N_UNKNOWN):
        A[i, i] += pw[i]
    b[0] += pw[0]
    b[1] += pw[1]
    b[2] += pw[2]
    return A, b


@numba.njit(cache=True)
def _solve_offset_in_cell(A, b, d_max):
    """The least squares with the offset (the fifth unknown) held to ``|delta| <= d_max``: the
    unconstrained solution if it is inside, else the other four solved with ``delta`` on the
    bound (the constraint is active).  Free, the offset took up what the four miss when the
    plant leaves the estimator's equation: under a load step of -0.5 N m mid-move it reached
    2600 counts and the paper's regime-1 move overshot 163 counts (0.19 held in the cell)."""
    th = _solve_spd(A, b)
    if abs(th[4]) <= d_max:
        return th
    d = d_max if th[4] > 0.0 else -d_max
    A4 = np.empty((4, 4))
    b4 = np.empty(4)
    for i in range(4):
        b4[i] = b[i] - A[i, 4] * d
        for j in range(4):
            A4[i, j] = A[i, j]
    t4 = _solve_spd(A4, b4)
    for i in range(4):
        th[i] = t4[i]
    th[4] = d
    return th


@numba.njit(cache=True)
def _set_estimates(S, P0, P, th, lo, hi, l_max):
    """The estimates projected onto their box, and the adapted model ``P`` from them."""
    al = _clip(th[0], lo, hi)
    be = _clip(th[1], lo, hi)
    ga = _clip(th[2], lo, hi)
    la = _clip(th[3], -l_max, l_max)
    S[_EST], S[_EST + 1], S[_EST + 2], S[_EST + 3] = al, be, ga, la
    sk = be / al
    sj = sk / al
    sf = ga * sj
    P[_J_M] = P0[_J_M] * sj
    P[_J_1] = P0[_J_1] * sj
    P[_J_2] = P0[_J_2] * sj
    P[_K_M] = P0[_K_M] * sk
    P[_K_E] = P0[_K_E] * sk
    P[_B_M] = P0[_B_M] * sf
    P[_J_1 + 1] = P0[_J_1 + 1] * sf
    P[_J_1 + 2] = P0[_J_1 + 2] * sf
    P[_J_2 + 1] = P0[_J_2 + 1] * sf
    P[_J_2 + 2] = P0[_J_2 + 2] * sf
    P[LOAD] = la * sj
