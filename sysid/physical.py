"""What a fit estimates for a given ``[fixed]`` set, and the physical values it gives back.

The drive's equation per volt (:mod:`sysid.model`) has the parameters ``theta`` (``a_M``,
``a_Ji``, ``c_M``, ``c_bi``, ``c_Fi``, ``u0``); the rig fixes any subset of the physical
ones (``motor.*``, ``link.regime*.*``).  A :class:`Plan` says, for that subset, which
per-volt values are **free** (fitted), **const** (held: known from fixed values and a known
scale), **tied** to the unknown scale ``s_K = R_M/k_m`` (held physical values whose per-volt
value is proportional to it, so they *give* the scale) or **lumped** (only seen in a sum:
set to 0, their representative carries the sum).

Groups.  Every per-volt value is a weighted sum of physical ones, a *group*: on a crank drive
each scaled value is its own group (``a_J1 = J_1/(K_G^2 K_Mb)``) and ``c_M = k_E + b_M/K_Mb``;
on a fixed-ratio drive ``g = 1/K_D`` is constant, so ``a_M`` stands for
``(J_M + J_1 g^2/K_G^2)/K_Mb`` and ``c_M`` for ``k_E + (b_M + b_1 g^2/K_G^2)/K_Mb``
(``a_J1`` and ``c_b1`` are lumped structurally).  A group whose members are all fixed is
held; a group with one unknown member gives it (the fixed ones subtracted after the fit);
two unknowns are a combination (the link's share set to 0, the sum reported).

The scale ``K_Mb = k_m/R_M`` (:func:`scale_mode`):

* ``known``: ``R_M`` and ``k_m`` are fixed or measured (a current column; ``k_m = k_E``);
* ``tied``: not known, but a fully fixed group (a datasheet inertia, a measured friction)
  gives it: ``s_K`` is fitted with the rest, then ``k_m = R_M/s_K`` (or ``R_M = k_m s_K``);
* ``damping``: ``R_M`` known, nothing else: ``k = k_E = k_m`` from the damping
  ``c_M = k + B R_M/k`` with the fixed viscous terms ``B`` (the unknown ones set to 0);
* otherwise refused (the message says what to fix).

:func:`resolve` maps per-volt values (and the electrical fit) to every physical value and
combination; :func:`physical_table` adds standard errors by the delta method on that map
(numerical Jacobian, the fit's covariance and the electrical one taken independent) and the
status of each row (``fixed``, ``identified``, ``weak``, ``derived``, ``combination``).

Examples
--------
>>> from sysid.rig import PartialParams, Rig
>>> rig = Rig(PartialParams({"geometry.K_G": 66.0, "geometry.K_D": 3.0}),
...           PartialParams({"motor.R_M": 2.0, "motor.k_E": 0.05}))
>>> plan = make_plan(rig, R_M=None, k_E=None, offset=False)
>>> plan.mode, plan.free, plan.lumped
('known', ['a_M', 'c_M', 'c_F1'], {'a_J1': 'a_M', 'c_b1': 'c_M'})
>>> rig = Rig(rig.known, PartialParams({"motor.R_M": 2.0, "link.regime1.M_FR": 0.5}))
>>> plan = make_plan(rig, R_M=None, k_E=None, offset=False)
>>> plan.mode, plan.free, plan.tied          # M_FR gives the scale: c_F1 = 0.5/66 s_K
('tied', ['a_M', 'c_M', 's_K'], {'c_F1': (0.0, 0.007575757575757576)})
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import IdentificationError
from .identifiability import status_of
from .model import gear_factor, physical_name, theta_names

__all__ = [
    "SCALE",
    "Plan",
    "make_plan",
    "scale_mode",
    "resolve",
    "physical_table",
    "groups_of",
    "ORDER",
]

#: The fitted scale ``R_M/k_m`` (``1/K_Mb``, V/(N m)) when fixed values give it.
SCALE = "s_K"

#: Rows of the parameter table, in this order.
ORDER = (
    "motor.R_M",
    "motor.k_E",
    "motor.k_m",
    "motor.J_M",
    "link.regime1.J",
    "link.regime2.J",
    "link.regime1.b",
    "link.regime2.b",
    "link.regime1.M_FR",
    "link.regime2.M_FR",
    "motor.b_M",
)


def groups_of(rig) -> tuple[dict[str, list[tuple[str, float]]], dict[str, str]]:
    """The drive's groups: per-volt representative -> [(physical path, weight)] with
    ``theta = sum(weight * value) / K_Mb`` (plus ``k_E`` for ``c_M``), and the structurally
    lumped names (fixed-ratio drive: ``a_J1`` in ``a_M``, ``c_b1`` in ``c_M``).

    >>> from sysid.rig import PartialParams, Rig
    >>> groups_of(Rig(PartialParams({"geometry.K_G": 10.0, "geometry.K_D": 2.0})))[0]["a_M"]
    [('motor.J_M', 1.0), ('link.regime1.J', 0.0025)]
    """
    K_G = rig.K_G
    if rig.fixed_ratio:
        g2 = 1.0 / float(rig.known["geometry.K_D"]) ** 2
        return (
            {
                "a_M": [("motor.J_M", 1.0), ("link.regime1.J", g2 / K_G**2)],
                "c_F1": [("link.regime1.M_FR", 1.0 / K_G)],
                "c_M": [("motor.b_M", 1.0), ("link.regime1.b", g2 / K_G**2)],
            },
            {"a_J1": "a_M", "c_b1": "c_M"},
        )
    groups = {
        n: [(physical_name(n), 1.0 / gear_factor(n, K_G))]
        for n in theta_names(False, False)
        if n != "c_M"
    }
    groups["c_M"] = [("motor.b_M", 1.0)]
    return groups, {}


def _k_known(fx: Mapping, k_E_meas):
    """``(k_m, k_E)`` known before the fit: fixed, or the electrical fit's ``k_E``
    (``k_m = k_E`` in SI units when only one is known); None where unknown."""
    kE = fx.get("motor.k_E", fx.get("motor.k_m", k_E_meas))
    km = fx.get("motor.k_m", kE)
    return km, kE


def scale_mode(rig, R_M=None, k_E=None) -> str:
    """``known``, ``tied`` or ``damping`` (see the module docstring), or
    :class:`IdentificationError` naming the rig file and what to fix.

    ``R_M``, ``k_E``: the electrical fit's values (None without a current column).
    """
    fx = rig.fixed
    R = fx.get("motor.R_M", R_M)
    km, kE = _k_known(fx, k_E)
    if R is not None and km is not None:
        return "known"
    groups, _ = groups_of(rig)
    ties = [n for n, mem in groups.items() if n != "c_M" and all(p in fx for p, _ in mem)]
    if R is None and kE is not None and all(p in fx for p, _ in groups["c_M"]):
        ties.append("c_M")
    if ties:
        if R is None and km is None:
            held = ", ".join(p for n in ties for p, _ in groups[n])
            raise IdentificationError(
                f"{rig.source}: without a current column the fixed {held} give only the ratio "
                "k_m/R_M, not R_M and k_m apart: fix motor.R_M (or motor.k_m) in [fixed] of "
                "the rig file, or add a 'current' column to a log"
            )
        return "tied"
    if R is not None:
        return "damping"
    raise IdentificationError(
        f"{rig.source}: the scale of the drive cannot be identified from voltage and position "
        "alone: add a 'current' column to a log or fix motor.R_M in [fixed] of the rig file "
        "(or fix motor.k_m and a motor or link value such as motor.J_M)"
    )


@dataclass(frozen=True)
class Plan:
    """Which per-volt values a fit estimates (see the module docstring).

    ``names``: the drive's per-volt parameters (:func:`sysid.model.theta_names`);
    ``free``: the fitted ones, in order (``s_K`` last when the scale is tied); ``const``:
    held values (0 for the lumped ones); ``tied``: ``name -> (c0, c1)``, the value
    ``c0 + c1 s_K``; ``lumped``: name -> its representative; ``K_Mb``: the scale when known.
    """

    names: list[str]
    free: list[str]
    const: dict[str, float]
    tied: dict[str, tuple[float, float]]
    lumped: dict[str, str]
    mode: str
    K_Mb: float | None
    data_lumped: dict[str, str] = field(default_factory=dict)  # found by the inverse stage

    def expand(self, values: Mapping[str, float]) -> dict[str, float]:
        """Every per-volt value (``s_K`` included) from the free ones.

        >>> p = Plan(["a_M", "c_F1"], ["a_M", "s_K"], {}, {"c_F1": (0.0, 2.0)}, {}, "tied",
        ...          None)
        >>> p.expand({"a_M": 1.0, "s_K": 3.0})
        {'a_M': 1.0, 's_K': 3.0, 'c_F1': 6.0}
        """
        th = dict(self.const)
        th.update({n: float(values[n]) for n in self.free})
        for n, (c0, c1) in self.tied.items():
            th[n] = c0 + c1 * th[SCALE]
        return th

    def with_lumped(self, extra: Mapping[str, str]) -> "Plan":
        """The plan with more names lumped (set to 0, no longer fitted)."""
        if not extra:
            return self
        return replace(
            self,
            free=[n for n in self.free if n not in extra],
            const={**self.const, **{n: 0.0 for n in extra}},
            lumped={**self.lumped, **extra},
            data_lumped={**self.data_lumped, **extra},
        )


def make_plan(rig, R_M=None, k_E=None, offset=False) -> Plan:
    """The plan for the rig's ``[fixed]`` set; ``R_M``, ``k_E`` from a current column."""
    fx = rig.fixed
    mode = scale_mode(rig, R_M, k_E)
    R = fx.get("motor.R_M", R_M)
    km, kE = _k_known(fx, k_E)
    K_Mb = km / R if mode == "known" else None
    groups, lumped = groups_of(rig)
    names = theta_names(rig.fixed_ratio, offset)
    free, const, tied = [], {}, {}
    for n in names:
        if n in lumped:
            const[n] = 0.0
            continue
        mem = groups.get(n)
        held = mem is not None and all(p in fx for p, _ in mem) and (n != "c_M" or kE is not None)
        if not held:
            free.append(n)
            continue
        B = sum(w * fx[p] for p, w in mem)
        c0 = kE if n == "c_M" else 0.0
        if mode == "known":
            const[n] = c0 + B / K_Mb
        else:  # tied (damping has no held group)
            tied[n] = (c0, B)
    if mode == "tied":
        free.append(SCALE)
    return Plan(names + ([SCALE] if mode == "tied" else []), free, const, tied, lumped, mode, K_Mb)


# ---- per-volt -> physical ------------------------------------------------------------------
@dataclass
class _Resolved:
    values: dict  # physical path -> value (offset.M_0 too)
    combos: dict  # expression -> (value, unit)
    K_Mb: float


def resolve(plan: Plan, rig, th: Mapping[str, float], R_meas=None, kE_meas=None) -> _Resolved:
    """Every physical value and combination from the per-volt values ``th`` (all of them,
    :meth:`Plan.expand`) and the electrical fit's ``R_M``, ``k_E`` (None without one)."""
    fx = rig.fixed
    groups, _ = groups_of(rig)
    R = fx.get("motor.R_M", R_meas)
    km, kE = _k_known(fx, kE_meas)
    visc = groups["c_M"]
    visc_unknown = [p for p, _ in visc if p not in fx]
    cM = th["c_M"]
    if plan.mode == "known":
        K = km / R
    elif plan.mode == "tied":
        K = 1.0 / th[SCALE]
        if R is None:
            R = km / K
        else:
            km = R * K
            if "motor.k_E" not in fx:
                # k_E = k_m (SI) while a viscous term is free to take the rest of the
                # damping; with every viscous term held, the damping gives k_E
                kE = km if visc_unknown else cM - sum(w * fx[p] for p, w in visc) / K
    else:  # damping: c_M = k + B R/k
        B = sum(w * fx[p] for p, w in visc if p in fx)
        disc = cM * cM - 4.0 * B * R
        if not disc > 0:
            held = ", ".join(p for p, _ in visc if p in fx)
            raise IdentificationError(
                f"{rig.source}: the fixed {held} is too large for the identified damping "
                f"k_E + b_M R_M/k_m = {cM:.4g} V s/rad"
            )
        k = 0.5 * (cM + math.sqrt(disc))
        K, km, kE = k / R, k, k
    vals = {"motor.R_M": R, "motor.k_E": kE, "motor.k_m": km}
    combos = {}
    for n, mem in groups.items():
        total = (th[n] - (kE if n == "c_M" else 0.0)) * K  # sum(weight * value)
        unknown = [(p, w) for p, w in mem if p not in fx]
        vals.update({p: fx[p] for p, _ in mem if p in fx})
        if not unknown:
            continue
        if plan.mode == "damping" and n == "c_M":
            for p, _ in unknown:
                vals[p] = 0.0  # absorbed by k_E
            continue
        rest = total - sum(w * fx[p] for p, w in mem if p in fx)
        (p0, w0), others = unknown[0], unknown[1:]
        for p, _ in others:
            vals[p] = 0.0  # only the sum is identifiable
        vals[p0] = rest / w0
        if others:
            expr = "J_M + J_1/(K_G K_D)^2" if n == "a_M" else "b_M + b_1/(K_G K_D)^2"
            unit = "kg m^2" if n == "a_M" else "N m s/rad"
            combos[expr] = (vals[p0], unit)
    # data-dependent lumps (crank drive: a link viscous term seen only with the motor's)
    for n in plan.data_lumped:
        if n.startswith("c_b"):
            vals[physical_name(n)] = 0.0
    if plan.data_lumped and "motor.b_M" not in fx:
        combos["b_M + " + " + ".join(f"b_{n[-1]} g^2/K_G^2" for n in plan.data_lumped)] = (
            vals["motor.b_M"],
            "N m s/rad",
        )
    lump_b = rig.fixed_ratio and "motor.b_M" not in fx and "link.regime1.b" not in fx
    combos["K_Ma = b_M + k_E k_m/R_M" + (" + b_1/(K_G K_D)^2" if lump_b else "")] = (
        vals["motor.b_M"] + kE * K,
        "N m s/rad",
    )
    if "u0" in th:
        vals["offset.M_0"] = th["u0"] * K
    return _Resolved(vals, combos, K)


def _kinds(plan: Plan, rig, electrical: bool) -> dict[str, tuple[str, str, str | None]]:
    """Per physical path: (kind, note, carrier per-volt name); kind is fixed, estimated,
    measured, derived or combination."""
    fx = rig.fixed
    groups, _ = groups_of(rig)
    out = {}
    for path in ("motor.R_M", "motor.k_E", "motor.k_m"):
        if path in fx:
            out[path] = ("fixed", "", None)
    mode = plan.mode
    if electrical:
        out.setdefault("motor.R_M", ("measured", "from u = R_M i + k_E omega", None))
        held_k = "motor.k_E" in fx or "motor.k_m" in fx
        out.setdefault(
            "motor.k_E",
            ("derived", "k_E = k_m (SI)", None)
            if held_k
            else ("measured", "from u = R_M i + k_E omega", None),
        )
        out.setdefault("motor.k_m", ("derived" if held_k else "measured", "k_m = k_E (SI)", None))
    elif mode == "known":
        out.setdefault("motor.k_E", ("derived", "k_E = k_m (SI)", None))
        out.setdefault("motor.k_m", ("derived", "k_m = k_E (SI)", None))
    elif mode == "tied":
        held = ", ".join(p for n in plan.tied for p, _ in groups[n])
        if "motor.R_M" not in out:
            out["motor.R_M"] = (
                "derived",
                f"R_M = k_m (R_M/k_m), the ratio from the fixed {held}",
                SCALE,
            )
        if "motor.k_m" not in out:
            out["motor.k_m"] = (
                "derived",
                f"k_m = R_M/(R_M/k_m), the ratio from the fixed {held}",
                SCALE,
            )
        visc_unknown = [p for p, _ in groups["c_M"] if p not in fx]
        out.setdefault(
            "motor.k_E",
            (
                "derived",
                "k_E = k_m (SI)"
                if visc_unknown
                else "from the damping k_E + b_M R_M/k_m (viscous terms fixed)",
                "c_M",
            ),
        )
    else:
        for path in ("motor.k_E", "motor.k_m"):
            out.setdefault(path, ("derived", "from k_E + b_M R_M/k_m (k_m = k_E)", "c_M"))
    for n, mem in groups.items():
        unknown = [p for p, _ in mem if p not in fx]
        for p, _ in mem:
            if p in fx:
                out[p] = ("fixed", "", None)
        if not unknown:
            continue
        if mode == "damping" and n == "c_M":
            for p in unknown:
                out[p] = (
                    "combination",
                    "only k_E + b_M R_M/k_m is identifiable without current: set to 0"
                    if p == "motor.b_M"
                    else "absorbed by the damping k_E + b_M R_M/k_m without current: set to 0",
                    None,
                )
            continue
        if len(unknown) == 1:
            out[unknown[0]] = ("estimated", "", n)
        elif n == "a_M":
            out[unknown[0]] = (
                "combination",
                "contains the link inertia: only J_M + "
                "J_1/(K_G K_D)^2 is identifiable (fixed-ratio drive)",
                n,
            )
            out[unknown[1]] = (
                "combination",
                "only in J_M + J_1/(K_G K_D)^2: set to 0 (the "
                "file holds POSITIVE_FLOOR = 1e-12), see the combination table",
                None,
            )
        else:
            out[unknown[0]] = (
                "combination",
                "contains the link viscous friction: only their sum is identifiable",
                n,
            )
            out[unknown[1]] = (
                "combination",
                "only in b_M + b_1/(K_G K_D)^2: set to 0, see the combination table",
                None,
            )
    for n in plan.data_lumped:
        out[physical_name(n)] = (
            "combination",
            f"only with the motor's viscous friction "
            f"(b_M + b_{n[-1]} g^2/K_G^2): set to 0, see the combination "
            "table",
            None,
        )
        if "motor.b_M" not in fx:
            out["motor.b_M"] = (
                "combination",
                "contains the link viscous friction: only their sum is identifiable",
                "c_M",
            )
    if "u0" in plan.names:
        out["offset.M_0"] = (
            "estimated",
            "constant torque at the motor shaft (not part of the model file)",
            "u0",
        )
    return out


def _flat(r: _Resolved) -> tuple[list, np.ndarray]:
    keys = [("v", k) for k in r.values] + [("c", k) for k in r.combos]
    return keys, np.array([r.values[k] for k in r.values] + [v for v, _ in r.combos.values()])


@dataclass
class PhysicalTable:
    """Rows (name, estimate, std_error, ci95_low, ci95_high, status, effect_to_noise, note),
    combinations (expression, estimate, std_error, unit), the resolved scale."""

    rows: list[dict]
    combos: list[dict]
    values: dict
    R_M: float
    k_E: float
    k_m: float
    K_Mb: float


def _row(name, est, std, status, note="", effect=float("nan")):
    lo, hi = (est - 1.96 * std, est + 1.96 * std) if np.isfinite(std) else (est, est)
    return {
        "name": name,
        "estimate": float(est),
        "std_error": float(std),
        "ci95_low": float(lo),
        "ci95_high": float(hi),
        "status": status,
        "effect_to_noise": float(effect),
        "note": note,
    }


def physical_table(
    plan: Plan,
    rig,
    theta: Mapping[str, float],
    cov: np.ndarray,
    effect: Mapping[str, float],
    electrical=None,
) -> PhysicalTable:
    """The parameter table of a fit: ``theta`` its per-volt values (the free ones at least),
    ``cov`` their covariance (order ``plan.free``), ``effect`` each free value's effect to
    noise; ``electrical`` the :class:`~sysid.electrical.ElectricalFit` or None."""
    free = plan.free
    x = np.array([theta[n] for n in free], float)
    R_e = electrical.R_M if electrical is not None else None
    k_e = electrical.k_E if electrical is not None else None
    e_cov = np.asarray(electrical.cov, float) if electrical is not None else np.zeros((2, 2))
    v0 = np.concatenate([x, [R_e or 0.0, k_e or 0.0]])
    C = np.zeros((len(v0), len(v0)))
    C[: len(x), : len(x)] = np.asarray(cov, float).reshape(len(x), len(x))
    C[len(x) :, len(x) :] = e_cov

    def f(v):
        th = plan.expand(dict(zip(free, v[: len(x)])))
        return resolve(
            plan,
            rig,
            th,
            v[len(x)] if R_e is not None else None,
            v[len(x) + 1] if k_e is not None else None,
        )

    r0 = f(v0)
    keys, y0 = _flat(r0)
    Jac = np.zeros((len(y0), len(v0)))
    for j in range(len(v0)):
        if C[j, j] <= 0:
            continue
        h = 1e-6 * max(abs(v0[j]), 1e-12)
        vp, vm = v0.copy(), v0.copy()
        vp[j] += h
        vm[j] -= h
        Jac[:, j] = (_flat(f(vp))[1] - _flat(f(vm))[1]) / (2 * h)
    std = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", Jac, C, Jac), 0.0))
    sd = dict(zip(keys, std))
    kinds = _kinds(plan, rig, electrical is not None)
    groups, _ = groups_of(rig)
    rows = []
    for path in (*ORDER, "offset.M_0"):
        if path not in r0.values or path not in kinds:
            continue
        kind, note, carrier = kinds[path]
        est, s = r0.values[path], sd[("v", path)]
        eff = float("nan")
        if carrier is not None and carrier in effect:
            eff = effect[carrier] * _share(path, carrier, r0, groups, rig)
        if kind == "fixed":
            rows.append(_row(path, est, 0.0, "fixed"))
        elif kind == "measured":
            rows.append(_row(path, est, s, "identified", note))
        elif kind == "derived":
            rows.append(_row(path, est, s, "derived", note))
        elif kind == "combination":
            rows.append(
                _row(
                    path,
                    est,
                    s if carrier else float("nan"),
                    "combination",
                    note,
                    eff if carrier else float("nan"),
                )
            )
        else:
            eff = eff if np.isfinite(eff) else float("inf")
            st = status_of(est, s, eff)
            rows.append(
                _row(
                    path,
                    est,
                    s,
                    st,
                    note or ("effect below the noise of these logs" if st == "weak" else ""),
                    eff,
                )
            )
    combos = [
        {"expression": e, "estimate": float(v), "std_error": float(sd[("c", e)]), "unit": u}
        for e, (v, u) in r0.combos.items()
    ]
    combos = [c for c in combos if not c["expression"].startswith("K_Ma")] + [
        c for c in combos if c["expression"].startswith("K_Ma")
    ]
    return PhysicalTable(
        rows,
        combos,
        dict(r0.values),
        r0.values["motor.R_M"],
        r0.values["motor.k_E"],
        r0.values["motor.k_m"],
        r0.K_Mb,
    )


def _share(path, carrier, r: _Resolved, groups, rig) -> float:
    """The part of its carrier's effect a physical value has: its term over the group's
    total (``1`` for a value alone in its group)."""
    if carrier in ("u0", SCALE) or carrier not in groups:
        return 1.0
    mem = groups[carrier]
    w = dict(mem).get(path)
    if w is None:
        return 1.0
    terms = [abs(ww * r.values.get(p, 0.0)) for p, ww in mem]
    if carrier == "c_M":
        terms.append(abs(r.values["motor.k_E"] * r.K_Mb))
    tot = sum(terms)
    return abs(w * r.values.get(path, 0.0)) / tot if tot > 0 else 1.0
