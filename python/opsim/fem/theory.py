"""Closed-form references that the FEM solution is verified against (docs/theory.md §5).

Cantilever of length L, rectangular section b x h (h along the load), clamped at x = 0:

* Euler–Bernoulli: tip load F gives δ = F L³ / (3 E I); a uniform line load q = ρ g b h gives
  δ = q L⁴ / (8 E I), with I = b h³ / 12 (Timoshenko & Gere, *Mechanics of Materials*).
* Timoshenko adds the shear deflection: F L / (κ G A) for the tip load and q L² / (2 κ G A) for
  the uniform load, with Cowper's shear coefficient for a rectangle
  κ = 10 (1 + ν) / (12 + 11 ν) (Cowper, J. Appl. Mech. 33 (1966) 335–340).
* Natural frequencies of the clamped–free Euler–Bernoulli beam:
  ω_n = (β_n L)² sqrt(E I / (ρ A L⁴)), cos(β L) cosh(β L) = −1, β_1 L = 1.8751,
  β_2 L = 4.6941, β_3 L = 7.8548 (Rao, *Vibration of Continuous Systems*, 2007, §11.5).
* Saint-Venant torsion of a rectangle a x c (a ≥ c): J = a c³ [1/3 − (64/π⁵)(c/a)
  Σ_{n odd} tanh(n π a / (2c)) / n⁵], twist θ = T L / (G J) (Timoshenko & Goodier, *Theory of
  Elasticity*, 3rd ed., §109).
* Large deflection (elastica) of a cantilever under a dead vertical tip load, α = F L² / (E I):
  E I θ'' = −F cos θ, θ(0) = 0, θ'(L) = 0 (Bisshopp & Drucker, Q. Appl. Math. 3 (1945) 272).
* Homogeneous uniaxial stress of the compressible Neo-Hookean solid (see
  :mod:`opsim.fem.material`): lateral stretch t from μ (t − 1/t) + λ ln(s t²)/t = 0, nominal
  stress P = μ (s − 1/s) + λ ln(s t²)/s for the axial stretch s.
"""

from __future__ import annotations

import math

from scipy import integrate, optimize

__all__ = [
    "BETA_L",
    "second_moment",
    "cowper_shear_coefficient",
    "euler_bernoulli_deflection",
    "timoshenko_deflection",
    "cantilever_frequencies_hz",
    "torsion_constant_rectangle",
    "elastica_tip_load",
    "neo_hookean_uniaxial",
]


def _beta_l(n: int) -> float:
    """n-th root (1-based) of cos(x) cosh(x) = -1."""
    guess = (2 * n - 1) * math.pi / 2
    return float(
        optimize.brentq(
            lambda x: math.cos(x) * math.cosh(x) + 1.0, guess - 1.0 if n > 1 else 1.0, guess + 1.0
        )
    )


BETA_L = tuple(_beta_l(n) for n in (1, 2, 3, 4, 5))
"""Roots β_n L of cos(βL) cosh(βL) = −1: 1.87510, 4.69409, 7.85476, 10.9955, 14.1372."""


def second_moment(width: float, height: float) -> float:
    """Second moment of area I = b h³ / 12 for bending in the direction of ``height``."""
    return width * height**3 / 12.0


def cowper_shear_coefficient(nu: float) -> float:
    """Cowper's Timoshenko shear coefficient of a rectangular section, 10(1+ν)/(12+11ν)."""
    return 10.0 * (1.0 + nu) / (12.0 + 11.0 * nu)


def euler_bernoulli_deflection(
    length: float,
    width: float,
    height: float,
    E: float,
    *,
    tip_force: float = 0.0,
    line_load: float = 0.0,
) -> float:
    """Euler–Bernoulli tip deflection of a cantilever (m, in the direction of the load).

    Parameters
    ----------
    length, width, height : float
        L, b and h (m); the load acts along h.
    E : float
        Young's modulus (Pa).
    tip_force : float, optional
        Force F at the free end (N).
    line_load : float, optional
        Uniform load q per unit length (N/m), e.g. ρ g b h for the own weight.

    Returns
    -------
    float
        F L³/(3EI) + q L⁴/(8EI).
    """
    inertia = second_moment(width, height)
    return tip_force * length**3 / (3 * E * inertia) + line_load * length**4 / (8 * E * inertia)


def timoshenko_deflection(
    length: float,
    width: float,
    height: float,
    E: float,
    nu: float,
    *,
    tip_force: float = 0.0,
    line_load: float = 0.0,
    shear_coefficient: float | None = None,
) -> float:
    """Timoshenko tip deflection: Euler–Bernoulli plus shear, F L/(κGA) + q L²/(2κGA).

    Parameters
    ----------
    length, width, height, E, tip_force, line_load
        As in :func:`euler_bernoulli_deflection`.
    nu : float
        Poisson's ratio (for G and κ).
    shear_coefficient : float, optional
        κ; default Cowper's :func:`cowper_shear_coefficient`.

    Returns
    -------
    float
        The tip deflection (m).
    """
    kappa = cowper_shear_coefficient(nu) if shear_coefficient is None else shear_coefficient
    G = E / (2 * (1 + nu))
    area = width * height
    shear = tip_force * length / (kappa * G * area) + line_load * length**2 / (2 * kappa * G * area)
    return (
        euler_bernoulli_deflection(
            length, width, height, E, tip_force=tip_force, line_load=line_load
        )
        + shear
    )


def cantilever_frequencies_hz(
    length: float, width: float, height: float, E: float, density: float, n: int = 3
) -> list[float]:
    """Euler–Bernoulli bending frequencies (Hz) of a clamped–free beam, bending along ``height``.

    Parameters
    ----------
    length, width, height : float
        L, b, h (m).
    E, density : float
        Young's modulus (Pa) and density (kg/m³).
    n : int, optional
        How many (≤ 5).

    Returns
    -------
    list of float
        f_k = (β_k L)² sqrt(E I / (ρ A L⁴)) / (2π).
    """
    inertia = second_moment(width, height)
    area = width * height
    root = math.sqrt(E * inertia / (density * area * length**4))
    return [bl**2 * root / (2 * math.pi) for bl in BETA_L[:n]]


def torsion_constant_rectangle(width: float, height: float, terms: int = 50) -> float:
    """Saint-Venant torsion constant J of a solid rectangle (m⁴).

    Parameters
    ----------
    width, height : float
        The two sides.
    terms : int, optional
        Odd terms of the series kept (converges like n⁻⁵).

    Returns
    -------
    float
        J, with torsional stiffness G J.
    """
    a, c = max(width, height), min(width, height)
    s = sum(math.tanh(n * math.pi * a / (2 * c)) / n**5 for n in range(1, 2 * terms, 2))
    return a * c**3 * (1.0 / 3.0 - 64.0 / math.pi**5 * (c / a) * s)


def elastica_tip_load(alpha: float) -> tuple[float, float]:
    """Large-deflection cantilever under a dead vertical tip load (Bisshopp & Drucker 1945).

    Parameters
    ----------
    alpha : float
        Load parameter F L² / (E I) (≥ 0).

    Returns
    -------
    (float, float)
        Vertical deflection δ_v / L and horizontal shortening δ_h / L of the tip.

    Examples
    --------
    >>> v, h = elastica_tip_load(1.0)
    >>> round(v, 4), round(h, 4)
    (0.3017, 0.0564)
    """
    if alpha <= 0:
        return 0.0, 0.0

    def rhs(s, y):  # y = (theta, theta', x, z)
        return [y[1], -alpha * math.cos(y[0]), math.cos(y[0]), math.sin(y[0])]

    def shoot(k0):
        sol = integrate.solve_ivp(rhs, (0.0, 1.0), [0.0, k0, 0.0, 0.0], rtol=1e-11, atol=1e-13)
        return sol.y[:, -1]

    k0 = optimize.brentq(lambda k: shoot(k)[1], 1e-12 * alpha, alpha, xtol=1e-14)
    end = shoot(k0)
    return float(end[3]), float(1.0 - end[2])


def neo_hookean_uniaxial(stretch: float, E: float, nu: float) -> tuple[float, float]:
    """Homogeneous uniaxial stress of the compressible Neo-Hookean solid.

    Parameters
    ----------
    stretch : float
        Axial stretch s = 1 + axial strain (> 0).
    E, nu : float
        Small-strain Young's modulus and Poisson's ratio.

    Returns
    -------
    (float, float)
        Nominal (first Piola–Kirchhoff) axial stress P (Pa) and lateral stretch t.
    """
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))

    def lateral(t):
        return mu * (t - 1 / t) + lam * math.log(stretch * t * t) / t

    t = 1.0 if lam == 0 else float(optimize.brentq(lateral, 1e-6, 1e3, xtol=1e-15))
    P = mu * (stretch - 1 / stretch) + lam * math.log(stretch * t * t) / stretch
    return float(P), t
