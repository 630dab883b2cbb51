"""Fuzzy wavelet network (the paper's eqs. (3)-(7)).

Rule i:  IF x1 is A_1^i and ... and x_n is A_n^i THEN f_i = theta_i * f_wi, with

    A_j^i(x_j) = exp(-(((x_j - p1) / p2)^2)^(p3/2)),   0 < p3 <= 5          (4)
    Psi_{M,t}(x) = prod_j 2^(M/2) psi(2^M x_j - t_j),  psi(z) = (1 - z^2) e^(-z^2/2)  (5)
    f_wi = sum_k w_k Psi_{M_i,t^k}(x)
    f_hat(x) = sum_i mu_i(x) theta_i f_wi / sum_i mu_i(x) = theta^T zeta(x)      (6)

psi is the Mexican hat without its constant 2/(sqrt(3) pi^(1/4)); the weights absorb it.
zeta_i(x) = mu_hat_i(x) f_wi(x) is the fuzzy wavelet basis vector.  Everything is pure.

Inputs of very different ranges (an angle of +-1 rad beside a rate of +-10 rad/s) cannot
share one dilation per rule, so a network may carry input_scale: it then sees x_j / s_j
(all its parameters are in those units).  The paper is silent on this; s = 1 reproduces it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from math import exp

import numpy as np

from controller.errors import ModelFileError

SHAPE_MAX = 5.0
DILATION_MAX = 30  # |M|: 2^M and 2^(n M / 2) stay far inside the float range
TINY = 1e-300  # floor for the rule-strength sum, so zeta stays finite far from every centre


@dataclass(frozen=True)
class Rule:
    """One fuzzy rule: its membership functions and the wavelets of its sub-network."""

    dilation: int
    center: tuple[float, ...]
    width: tuple[float, ...]
    shape: tuple[float, ...]
    translations: tuple[tuple[float, ...], ...]
    weights: tuple[float, ...]
    theta0: float = 1.0


@dataclass(frozen=True)
class FWN:
    """A fuzzy wavelet network with n inputs; arrays are precomputed for a fast basis()."""

    rules: tuple[Rule, ...]
    input_scale: tuple[float, ...] | None = None  # the network sees x_j / input_scale_j

    def __post_init__(self) -> None:
        if not self.rules:
            raise ModelFileError("a network needs at least one rule, got 0")
        n = len(self.rules[0].center)
        if self.input_scale is not None:
            if len(self.input_scale) != n or not all(np.isfinite(v) and v > 0 for v in self.input_scale):
                raise ModelFileError(f"input_scale must hold {n} positive numbers, got {self.input_scale!r}")
        for i, r in enumerate(self.rules):
            where = f"rule {i}"
            if isinstance(r.dilation, bool) or not isinstance(r.dilation, int) or abs(r.dilation) > DILATION_MAX:
                raise ModelFileError(f"{where}: dilation must be an integer in [-{DILATION_MAX}, {DILATION_MAX}], "
                                     f"got {r.dilation!r}")
            for name in ("center", "width", "shape"):
                if len(getattr(r, name)) != n:
                    raise ModelFileError(f"{where}: {name} has {len(getattr(r, name))} entries, expected {n}")
            for j, (w, p3) in enumerate(zip(r.width, r.shape)):
                if not (np.isfinite(w) and w > 0):
                    raise ModelFileError(f"{where}: width[{j}] must be > 0, got {w!r}")
                if not (0.0 < p3 <= SHAPE_MAX):
                    raise ModelFileError(f"{where}: shape[{j}] (p3) must be in (0, 5], got {p3!r}")
            if len(r.translations) != len(r.weights) or not r.weights:
                raise ModelFileError(
                    f"{where}: needs as many translations as weights (>= 1), "
                    f"got {len(r.translations)} and {len(r.weights)}"
                )
            for k, t in enumerate(r.translations):
                if len(t) != n:
                    raise ModelFileError(f"{where}: translation {k} has {len(t)} entries, expected {n}")
            values = (*r.center, *r.width, *r.weights, r.theta0, *(v for t in r.translations for v in t))
            if not all(np.isfinite(values)):
                raise ModelFileError(f"{where}: all parameters must be finite numbers")

    @property
    def n_inputs(self) -> int:
        return len(self.rules[0].center)

    @property
    def n_rules(self) -> int:
        return len(self.rules)

    @property
    def n_wavelets(self) -> int:
        return sum(len(r.weights) for r in self.rules)

    @property
    def scale(self) -> tuple[float, ...]:
        return self.input_scale or (1.0,) * self.n_inputs

    def theta0(self) -> np.ndarray:
        return np.array([r.theta0 for r in self.rules], dtype=float)


@dataclass(frozen=True)
class Layout:
    """One or more networks flattened for evaluation (f and g share one pass).

    basis() is the hot path: plain floats, because at this size (tens of wavelets)
    interpreter loops beat numpy's per-call overhead by 2x.  basis_batch() is the
    vectorised form for training and plots; tests keep the two equal.
    """

    nets: tuple[FWN, ...]

    @staticmethod
    def of(*nets: FWN) -> "Layout":
        n = nets[0].n_inputs
        if any(net.n_inputs != n for net in nets):
            raise ModelFileError("networks evaluated together must have the same number of inputs")
        return Layout(tuple(nets))

    @cached_property
    def _scalar(self) -> tuple:
        n = self.nets[0].n_inputs
        out = []
        for net in self.nets:
            rules = []
            sc = net.scale
            for r in net.rules:
                dil = tuple(2.0 ** r.dilation / v for v in sc)
                amp = 2.0 ** (n * r.dilation / 2.0)
                wavelets = tuple((w * amp, tuple(t)) for t, w in zip(r.translations, r.weights))
                mf = tuple(zip((c * v for c, v in zip(r.center, sc)),
                               (1.0 / (w * v) for w, v in zip(r.width, sc)), r.shape))
                rules.append((dil, wavelets, mf))
            out.append(tuple(rules))
        return tuple(out)

    @cached_property
    def _arrays(self) -> dict[str, np.ndarray]:
        rules = [r for net in self.nets for r in net.rules]
        sc = [np.array(net.scale) for net in self.nets for _ in net.rules]
        n = self.nets[0].n_inputs
        scale, trans, amp, owner = [], [], [], []
        for i, r in enumerate(rules):
            for t, w in zip(r.translations, r.weights):
                scale.append(2.0 ** r.dilation / sc[i])
                trans.append(t)
                amp.append(w * 2.0 ** (n * r.dilation / 2.0))
                owner.append(i)
        members = np.zeros((len(rules), len(owner)))
        members[owner, np.arange(len(owner))] = 1.0
        groups = np.zeros((len(self.nets), len(rules)))
        start = 0
        for gi, net in enumerate(self.nets):
            groups[gi, start:start + net.n_rules] = 1.0
            start += net.n_rules
        return dict(
            scale=np.array(scale)[None], trans=np.array(trans, dtype=float)[None],
            amp=np.array(amp), members=members,
            center=(np.array([r.center for r in rules], dtype=float) * sc)[None],
            inv_width=1.0 / (np.array([r.width for r in rules], dtype=float) * sc)[None],
            shape=np.array([r.shape for r in rules], dtype=float)[None], groups=groups,
        )

    def basis(self, x: Sequence[float]) -> list[float]:
        """zeta of every network at one point x, concatenated (eq. (6))."""
        if len(x) == 2:
            return self._basis2(x[0], x[1])
        out: list[float] = []
        for rules in self._scalar:
            mus = []
            fws = []
            for dil, wavelets, mf in rules:
                sx = [a * v for a, v in zip(dil, x)]
                fw = 0.0
                for amp, t in wavelets:
                    prod = amp
                    q = 0.0
                    for a, b in zip(sx, t):
                        z2 = (a - b) * (a - b)
                        prod *= 1.0 - z2
                        q += z2
                    fw += prod * exp(-0.5 * q)
                e = 0.0
                for v, (c, iw, p3) in zip(x, mf):
                    e += abs((v - c) * iw) ** p3
                mus.append(exp(-e))
                fws.append(fw)
            d = sum(mus)
            if d < TINY:
                d = TINY
            out.extend([m * w / d for m, w in zip(mus, fws)])
        return out

    @cached_property
    def _scalar2(self) -> tuple:
        """_scalar unrolled for two inputs: flat tuples, no inner loops."""
        return tuple(
            tuple((d1, d2, tuple((amp, t1, t2) for amp, (t1, t2) in wavelets), c1, iw1, p1, c2, iw2, p2)
                  for (d1, d2), wavelets, ((c1, iw1, p1), (c2, iw2, p2)) in rules)
            for rules in self._scalar)

    def _basis2(self, x1: float, x2: float) -> list[float]:
        """basis() for n = 2, the pendulum's hot path (same arithmetic, unrolled)."""
        out: list[float] = []
        for rules in self._scalar2:
            mus = []
            fws = []
            for d1, d2, wavelets, c1, iw1, p1, c2, iw2, p2 in rules:
                a = d1 * x1
                b = d2 * x2
                fw = 0.0
                for amp, t1, t2 in wavelets:
                    q1 = (a - t1) * (a - t1)
                    q2 = (b - t2) * (b - t2)
                    fw += amp * (1.0 - q1) * (1.0 - q2) * exp(-0.5 * (q1 + q2))
                mus.append(exp(-(abs((x1 - c1) * iw1) ** p1 + abs((x2 - c2) * iw2) ** p2)))
                fws.append(fw)
            d = mus[0]
            for m in mus[1:]:
                d += m
            if d < TINY:
                d = TINY
            out.extend([m * w / d for m, w in zip(mus, fws)])
        return out

    def basis_batch(self, X: np.ndarray) -> np.ndarray:
        """zeta at many points X (N, n): (N, R).  Same math as basis()."""
        A = self._arrays
        X = np.asarray(X, dtype=float)
        z = A["scale"] * X[:, None, :] - A["trans"]
        z2 = z * z
        psi = A["amp"] * np.prod(1.0 - z2, axis=2) * np.exp(-0.5 * z2.sum(axis=2))
        fw = psi @ A["members"].T
        a = np.abs((X[:, None, :] - A["center"]) * A["inv_width"]) ** A["shape"]
        mu = np.exp(-a.sum(axis=2))
        denom = mu @ A["groups"].T
        return mu * fw / (np.maximum(denom, TINY) @ A["groups"])


def evaluate(net: FWN, X: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
    """f_hat at points X (N, n) with theta (default theta0): eq. (6)."""
    th = net.theta0() if theta is None else theta
    return Layout.of(net).basis_batch(np.atleast_2d(X)) @ th
