"""The presentation's proof, step by step, on a random group (``docs/theory.md``).

Claim (``docs/theory.md`` §4): Oriented Particles simulates particles tied by zero-length springs to
massless rigid frames; the frame's equilibrium is OP's (c, R), so OP's goals are the springs'
attachment points at equilibrium. Every step below is computed, and checked, numerically.

    python examples/theory_proof.py [--seed 0]

The last line printed is ``max check residual: <value>`` (all checks below 1e-9).
"""

from __future__ import annotations

import argparse

import numpy as np

import opsim
from opsim import model as om


def axial(M):
    """Axial vector of the antisymmetric part: axial(M − Mᵀ) = (M32 − M23, M13 − M31, M21 − M12)."""
    return np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    checks = {}

    n, k = 8, 40.0
    m = rng.uniform(0.5, 2.0, n)
    xbar = rng.uniform(-1, 1, (n, 3))
    F = np.eye(3) + rng.uniform(-0.3, 0.3, (3, 3))
    x = xbar @ F.T + rng.normal(scale=0.05, size=(n, 3)) + [2.0, -1.0, 0.5]
    M = m.sum()
    print(f"group of {n} particles, k = {k} 1/s², total mass {M:.3f} kg")

    print("\n1. Tensor-product form of the moment matrix")
    cbar, c = m @ xbar / M, m @ x / M
    q, p = xbar - cbar, x - c
    A = sum(m[i] * np.outer(p[i], q[i]) for i in range(n))  # Σ m_i p_i ⊗ q_i
    A_origin = sum(m[i] * np.outer(x[i], xbar[i]) for i in range(n)) - M * np.outer(c, cbar)
    checks["origin-relative form"] = np.abs(A - A_origin).max() / np.abs(A).max()
    print(f"   A = Σ m p qᵀ equals Σ m x x̄ᵀ − M c c̄ᵀ:      {checks['origin-relative form']:.1e}")

    print("\n2. Polar decomposition A = R S")
    R = opsim.polar_rotation(A)
    S = R.T @ A
    checks["R orthonormal"] = np.abs(R.T @ R - np.eye(3)).max()
    checks["S symmetric"] = np.abs(S - S.T).max() / np.abs(S).max()
    print(f"   RᵀR − I: {checks['R orthonormal']:.1e},  det R = {np.linalg.det(R):+.6f}")
    print(f"   S = RᵀA symmetric: |S − Sᵀ|/|S| = {checks['S symmetric']:.1e}")
    print(f"   eigenvalues of S: {np.round(np.linalg.eigvalsh((S + S.T) / 2), 4)} (≥ 0: a minimum)")

    print("\n3. The springs on the frame (R, t): force and torque")
    sf = om.SpringFrame(xbar, x, m, k=k)
    F_c = sf.force(R, c)
    checks["net force at t = c"] = np.linalg.norm(F_c) / (k * M)
    print(
        f"   F = k Σ m (x − R q − t) vanishes at t = c:     |F|/(kM) = {checks['net force at t = c']:.1e}"
    )
    Mm = sum(m[i] * np.outer(p[i], R @ q[i]) for i in range(n))  # Σ m p (Rq)ᵀ = A Rᵀ = R S Rᵀ
    checks["M = R S Rᵀ"] = np.abs(Mm - R @ S @ R.T).max() / np.abs(Mm).max()
    tau_formula = k * axial(Mm)  # k Σ (Rq) × p
    tau_model = sf.torque(R, c)
    checks["torque formula = model"] = np.linalg.norm(tau_formula - tau_model) / (k * M)
    checks["torque zero"] = np.linalg.norm(tau_model) / (k * M)
    print(f"   M = Σ m p (Rq)ᵀ = R S Rᵀ is symmetric:         {checks['M = R S Rᵀ']:.1e}")
    print(
        f"   τ = k axial(M − Mᵀ) (formula vs model):         {checks['torque formula = model']:.1e}"
    )
    print(
        f"   so τ = 0 at OP's frame:                         |τ|/(kM) = {checks['torque zero']:.1e}"
    )

    print("\n4. Independent equilibrium (Newton on SO(3) × R³, no polar decomposition)")
    eq = sf.equilibrium()
    checks["R* = R"] = np.abs(eq.rotation - R).max()
    checks["t* = c"] = np.abs(eq.translation - c).max()
    g = q @ R.T + c
    checks["goals"] = np.abs(eq.attachments - g).max()
    print(f"   |R* − R| = {checks['R* = R']:.1e}, |t* − c| = {checks['t* = c']:.1e}")
    print(f"   attachment points = OP goals R q + c:           {checks['goals']:.1e}")

    print("\n5. Oriented particles: springs over each ellipsoid's volume")
    radii = rng.uniform(0.1, 0.5, (n, 3))
    qr = rng.normal(size=(n, 4))
    qr /= np.linalg.norm(qr, axis=1, keepdims=True)
    qc = rng.normal(size=(n, 4))
    qc /= np.linalg.norm(qc, axis=1, keepdims=True)
    y, w, deg, bound = om.quadrature_rule()
    first = np.abs((w[:, None] * y).sum(0)).max()
    checks["first moment"] = first
    print(
        f"   quadrature: {len(w)} points, exact to degree {deg}; ∫ρ y dV = {first:.1e} (vanishes)"
    )
    Ai, err_d, err_p = [], 0.0, 0.0
    for i in range(n):
        Q = om.ellipsoid_second_moment(m[i], radii[i], qc[i], qr[i])
        derived, printed = om.ellipsoid_closed_forms(m[i], radii[i], qc[i], qr[i])
        s = m[i] * (radii[i] ** 2).max() / 5
        err_d = max(err_d, np.abs(Q - derived).max() / s)
        err_p = max(err_p, np.abs(Q - printed).max() / s)
        Ai.append(Q)
    checks["A_i = (1/5) m R D R̄ᵀ"] = err_d
    print(f"   ∫ρ (R_i y)(R̄_i y)ᵀ dV vs (1/5) m R D R̄ᵀ:        {err_d:.1e} (bound {bound:.1e})")
    print(f"   ... vs the printed (1/5) m D R:                 {err_p:.2f}  (does not match)")
    A_or = A + sum(Ai)
    R_or = opsim.polar_rotation(A_or)
    so = om.SpringFrame(xbar, x, m, k=k, rest_orientations=qr, orientations=qc, radii=radii)
    checks["oriented torque zero"] = np.linalg.norm(so.torque(R_or, c)) / (k * M)
    checks["oriented force zero"] = np.linalg.norm(so.force(R_or, c)) / (k * M)
    eqo = so.equilibrium()
    checks["oriented R* = R"] = np.abs(eqo.rotation - R_or).max()
    print(
        f"   with A + Σ A_i: |F|, |τ| at OP's frame = {checks['oriented force zero']:.1e}, "
        f"{checks['oriented torque zero']:.1e}; |R* − R| = {checks['oriented R* = R']:.1e}"
    )

    print("\n6. Homogenised constants (a prediction, docs/theory.md §6): ν = 0, E = k J n_p")
    h = 0.1
    body = opsim.Body.box(spacing=h, counts=(7, 7, 7), density=1000.0)
    mp = 1000.0 * h**3
    centre = int(np.argmin(np.linalg.norm(body.positions - body.positions.mean(0), axis=1)))
    for radius, members in [(1.0, 7), (np.sqrt(2), 19), (np.sqrt(3), 27)]:
        d = body.positions - body.positions[centre]
        grp = np.linalg.norm(d, axis=1) <= radius * h + 1e-9
        Q = mp * d[grp].T @ d[grp]
        J = np.trace(Q) / 3
        iso = np.abs(Q - J * np.eye(3)).max() / J
        print(
            f"   {grp.sum():>2}-member group: Σ m q qᵀ = J I with J = {J / (mp * h * h):.0f} m h² "
            f"(isotropy {iso:.0e}); E_model = k J / h³ = {J / h**3:.0f} · k Pa"
        )
        checks[f"isotropy {members}"] = iso

    worst = max(checks.values())
    print(f"\nmax check residual: {worst:.1e}")
    return 0 if worst < 1e-9 else 1


if __name__ == "__main__":
    raise SystemExit(main())
