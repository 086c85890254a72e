"""opsim.Material on bodies sampled from meshes (lattice with cut cells, blue noise): static
sag of a round cantilever against Timoshenko beam theory (an analytic reference), convergence
of the static solve, the conditioning bound that keeps a box's terms unchanged, the ν range
and the warning for oriented particles."""

import math
import time
import warnings

import numpy as np
import pytest
import trimesh

import opsim
from opsim.geometry import primitives
from opsim.material import formulation as fm
from opsim.material import material as mm

R, L, E, RHO = 0.05, 0.5, 1e5, 1000.0


def _cylinder():
    m = trimesh.creation.cylinder(radius=R, height=L, sections=64)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation([L / 2, 0, 0])
    return m


def _timoshenko_tip(nu, g, h):
    """Tip deflection of a round cantilever under its weight (clamp at the pinned layer's
    centre x = h/2, deflection read at x = L − h/2): Euler–Bernoulli plus the shear term
    with Cowper's κ = 6(1 + ν)/(7 + 6ν) for a circle."""
    A, II = math.pi * R**2, math.pi * R**4 / 4
    q = RHO * g * A
    ell, x = L - h / 2, L - h
    eb = q * x * x * (6 * ell**2 - 4 * ell * x + x * x) / (24 * E * II)
    kappa = 6 * (1 + nu) / (7 + 6 * nu)
    return eb + q * (ell * x - x * x / 2) / (kappa * E / (2 * (1 + nu)) * A)


def _sag(sampling, nu, *, g, radius=1.5, iterations=3000):
    h = R / 3
    mat = opsim.Material(E=E, nu=nu, density=RHO)
    body = mat.body_mesh(_cylinder(), spacing=h, sampling=sampling, group_radius=radius * h)
    body.pin(lambda p: p[:, 0] < 0.75 * h)
    w = opsim.World(integrator="physical", dt=1 / 60, gravity=(0.0, 0.0, -g))
    w.add_body(body)
    res = w.solve_static(tol=1e-6, max_iterations=iterations)
    x0 = body.positions
    tip = x0[:, 0] > x0[:, 0].max() - 0.75 * h
    sag = -np.average(w.positions[tip, 2] - x0[tip, 2], weights=body.masses[tip])
    return res, sag, h


@pytest.mark.parametrize("sampling", ["lattice", "blue-noise"])
def test_round_cantilever_sags_as_timoshenko(sampling):
    """Small load (g / 100: tip sag 2 % of the length), ν = 0. Before cut cells the 6-across
    lattice cylinder sagged 12 % less than the beam (its cells had 13 % too much area); with
    cut cells but ill-conditioned surface fits falling back to linear ones it sagged 5 % more;
    now within 1 %. Blue noise: within 4 % (−3.6 %; +0.1 % at ν = 0.2 and 0.45)."""
    res, sag, h = _sag(sampling, 0.0, g=0.0981)
    assert res.converged
    err = sag / _timoshenko_tip(0.0, 0.0981, h) - 1
    assert abs(err) < (0.015 if sampling == "lattice" else 0.04), err


@pytest.mark.parametrize("nu", [0.3, 0.45])
def test_static_solve_converges_on_a_blue_noise_cylinder(nu):
    """Full gravity (a sag of 80 % of the length). Before the conditioning bound on the fits
    the blue-noise cylinder at ν = 0.3 stalled at residual 0.27 after 3,000 iterations (fits
    amplifying the members' motion by up to 4e8); with the bound but a plain fall-back to the
    linear fit, ν = 0.45 still stalled (residual 0.93)."""
    res, sag, h = _sag("blue-noise", nu, g=9.81, iterations=3000)
    assert res.converged, res
    # large deflection: below the linear beam's (3.1× the length) but of the length's order
    assert 0.5 * L < sag < L


def test_lattice_stencils_stay_below_the_conditioning_bound():
    """The bound only touches irregular groups: on boxes every fit of 7, 19 and 27 members,
    corners included, amplifies by at most 81 (so a box's terms are today's)."""
    worst = 0.0
    for r in (1.0, 1.5, 1.75):
        b = opsim.Body.box(
            counts=(5, 4, 3), spacing=0.01, group_radius=r * 0.01 * (1 + 1e-6), oriented=False
        )
        w, hd = mm._scratch(b)
        g = mm._geometry(w, hd)
        J = fm.interior_moment(r * 0.01 * (1 + 1e-6), 0.01, 1000 * 1e-6)
        for k in range(len(g.centre)):
            idx = g.members[g.offsets[k] : g.offsets[k + 1]]
            x, m = g.rest[idx], g.masses[idx]
            for bb in (
                fm.centroid_fit_weights(x - m @ x / m.sum(), m),
                fm.centre_fit_weights(x - g.rest[k], m),
            ):
                if bb is not None:
                    worst = max(worst, fm.amplification(bb, J, 1000 * 1e-6))
    assert 60 < worst < fm.MAX_AMPLIFICATION


def test_blue_noise_groups_store_the_continuum_energy_of_a_uniform_strain():
    """Homogenisation per group: under a uniform small strain ε the springs of the complete
    (deep) groups store Σ (k_g/2) tr(ε Q_g ε) = μ Σ V_g |ε|² (continuum: μ|ε|² per volume)."""
    h = 0.02
    mat = opsim.Material(E=E, nu=0.0, density=RHO)
    body = mat.body_mesh(primitives.sphere(0.12), spacing=h, sampling="blue-noise")
    w, hd = mm._scratch(body)
    g = mm._geometry(w, hd)
    depth = fm.surface_depth(body.mesh, body.positions, h)
    ref = fm.body_reference(g, RHO, h, 1.5 * h, regular=False, depth=depth)
    assert ref.interior_groups >= fm.MIN_INTERIOR
    k = fm.group_stiffness(mat.mu, ref)
    eps = np.array([[1.0, 0.3, 0.0], [0.3, -0.5, 0.2], [0.0, 0.2, 0.4]]) * 1e-3
    c = ref.complete
    springs = 0.5 * np.einsum("g,ij,gjk,ki->", k[c], eps, g.Q[c], eps)
    assert springs == pytest.approx(mat.mu * ref.V[c].sum() * np.sum(eps * eps), rel=0.1)


def test_surface_depth_and_across_from_the_mesh():
    """Depth below a sphere's surface is R − |x| (analytic); a cylinder 6 spacings wide is 6
    across."""
    mesh = primitives.sphere(0.3, subdivisions=4)
    rng = np.random.default_rng(2)
    p = rng.normal(size=(400, 3))
    p *= (0.28 * rng.random(400) ** (1 / 3) / np.linalg.norm(p, axis=1))[:, None]
    d = fm.surface_depth(mesh, p, 0.03)
    # the mesh is inscribed in the sphere: its faces lie up to 0.3 (1 - cos) inside
    assert np.allclose(d, 0.3 - np.linalg.norm(p, axis=1), atol=2e-3)
    h = R / 3
    mat = opsim.Material(E=E, nu=0.25, density=RHO)
    w = opsim.World(integrator="physical")
    # an even number of rows counts whole: the middle lies between particles
    bar = mat.body_mesh(primitives.box((0.24, 0.04, 0.06)), spacing=0.01)
    assert mat.terms(w, bar).info["across"] == pytest.approx(4.0, abs=0.05)
    for sampling in ("lattice", "blue-noise"):
        body = mat.body_mesh(_cylinder(), spacing=h, sampling=sampling)
        w = opsim.World(integrator="physical")
        t = mat.terms(w, body)
        assert t.info["across"] == pytest.approx(2 * R / h, rel=0.08)


def test_nu_beyond_the_identified_factors_is_refused():
    rows = mm.CORRECTIONS["7/none"]
    top = min(max(r["nu"] for r in rows if r["across"] == a) for a in {r["across"] for r in rows})
    mat = opsim.Material(E=E, nu=min(top + 0.02, 0.49), density=RHO)
    with pytest.raises(ValueError, match=r"nu: .* identified for \(up to"):
        mat.physical_parameters(0.01, 1.0 * 0.01, across=4)
    w = opsim.World(integrator="physical")
    body = opsim.Body.box(counts=(6, 4, 4), spacing=0.01, group_radius=0.01 * 1.000001)
    body.oriented = False
    mat.attach(body)
    n0 = w.num_particles
    with pytest.raises(ValueError, match="nu: "):
        w.add_body(body)
    assert w.num_particles == n0
    # chosen factors are the user's to give
    chosen = opsim.Material(E=E, nu=top + 0.02, density=RHO, corrections=(1.0, 1.0))
    assert chosen.physical_parameters(0.01, 0.01, across=4).c_lam == 1.0


def test_physical_terms_warn_that_oriented_particles_are_not_calibrated():
    mat = opsim.Material(E=E, nu=0.2, density=RHO)
    body = mat.attach(opsim.Body.from_mesh(primitives.sphere(0.1), spacing=0.04))
    assert body.oriented
    with pytest.warns(UserWarning, match="oriented particles"):
        mat.terms(opsim.World(integrator="physical"), body)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        point = mat.body_mesh(primitives.sphere(0.1), spacing=0.04)
        mat.terms(opsim.World(integrator="physical"), point)


def test_terms_of_a_10k_particle_mesh_body_take_seconds():
    mesh = primitives.sphere(0.5, subdivisions=3)
    h = (mesh.volume / 10_000) ** (1 / 3)
    mat = opsim.Material(E=E, nu=0.3, density=RHO)
    body = mat.body_mesh(mesh, spacing=h)
    assert body.n > 9_000
    w = opsim.World(integrator="physical")
    t0 = time.perf_counter()
    w.add_body(body)
    assert time.perf_counter() - t0 < 60.0


def _bar_sag(layers, clamp):
    """Tip sag of a calibrated 20×4×4 bar (h = 2.5 cm, ν = 0.2) with its first ``layers``
    layers pinned (K u = f of the physical energy) and of the P2 FEM bar clamped at
    x = ``clamp`` (the solid beyond it, probed at the tip layer's particles)."""
    from opsim import fem
    from opsim.calibration.op_side import linear_stiffness, solve_linear

    h, E_, nu, g = 0.025, 1e4, 0.2, 1e-3
    body = opsim.Material(E_, nu, RHO).body_box(counts=(20, 4, 4), spacing=h)
    body.pin(lambda p: p[:, 0] < layers * h)
    w = opsim.World(integrator="physical", dt=1 / 60)
    w.add_body(body)
    m, x = w.masses, w.rest_positions
    f = np.zeros_like(x)
    f[:, 2] = -g * m
    u = solve_linear(linear_stiffness(w), f, w.pinned)
    tip = x[:, 0] > 0.5 - h
    op = -np.average(u[tip, 2], weights=m[tip])
    dom = fem.BoxDomain(0.5 - clamp, 4 * h, 4 * h, resolution=4, origin=(clamp, 0.0, 0.0))
    r = fem.cantilever(E=E_, nu=nu, density=RHO, load="gravity", gravity=g, domain=dom)
    P = r.solution.model.basis.probes(np.ascontiguousarray(x[tip].T))
    ref = -np.average((P @ r.solution.u).reshape(3, -1)[2], weights=m[tip])
    return op, ref


@pytest.mark.parametrize("layers", [1, 2])
def test_a_pinned_end_block_clamps_where_validate_shapes_clamps_the_fem(layers):
    """benchmarks/validate_shapes.py's support convention (``clamp_depth``): one pinned layer
    clamps on its centre plane (x = h/2, how the factors were identified), a block of n >= 2
    layers half a spacing behind its last layer's centres, x = (n − 1) h: the complete groups
    centred on that layer fit their gradient from a pinned member behind and a free one in
    front. Clamping the FEM at the last pinned centres instead leaves the 2-layer bar 9 %
    softer than the FEM; at the pinned region's boundary (the convention before) 12 %."""
    h = 0.025
    op, ref = _bar_sag(layers, 0.5 * h if layers == 1 else (layers - 1) * h)
    assert abs(op / ref - 1) < 0.03, op / ref - 1
    if layers == 2:
        op2, ref2 = _bar_sag(layers, 1.5 * h)
        assert op2 / ref2 - 1 > 0.07, op2 / ref2 - 1


def _terms_energy(mesh, h, nu, x_noise):
    body = opsim.Body.from_mesh(mesh, spacing=h, oriented=False, group_radius=1.5 * h)
    opsim.Material(1e4, nu, RHO).attach(body)
    world = opsim.World(integrator="physical", dt=1 / 60)
    world.add_body(body)
    x = np.asarray(world.rest_positions)
    world.positions = x + x_noise(x.shape)
    return world.energy_gradient()[0]


def test_the_cut_cell_amplification_bound_leaves_boxes_unchanged(monkeypatch):
    """``CUT_MAX_AMPLIFICATION`` (the experiment of validate_shapes.py --cut-amplification)
    acts on groups centred on cut cells only: a box of whole cells keeps its energy bit for
    bit under a drastic bound, while the cut-cell cylinder's changes."""
    rng = np.random.default_rng(7)
    noise = {}

    def x_noise(shape):
        if shape not in noise:
            noise[shape] = 1e-3 * rng.standard_normal(shape)
        return noise[shape]

    box = trimesh.creation.box(extents=(0.2, 0.1, 0.1))
    cyl = trimesh.creation.cylinder(radius=0.05, height=0.2, sections=16)
    base = [_terms_energy(m, 0.025, 0.45, x_noise) for m in (box, cyl)]
    monkeypatch.setattr(fm, "CUT_MAX_AMPLIFICATION", 10.0)
    bounded = [_terms_energy(m, 0.025, 0.45, x_noise) for m in (box, cyl)]
    assert bounded[0] == base[0]
    assert abs(bounded[1] / base[1] - 1) > 1e-3


def _imposed_field_energy(mesh, h, nu, c_lam, field):
    """½ uᵀK u of a lattice body of ``mesh`` (c_μ = 1, c_λ = ``c_lam``) under the imposed
    axial displacement ``field(x)`` (rest positions about their centroid), its lateral
    components free (the minimum over them)."""
    from opsim.calibration.op_side import linear_stiffness

    body = opsim.Body.from_mesh(
        mesh, spacing=h, sampling="lattice", oriented=False, group_radius=1.5 * h
    )
    opsim.Material(1e4, nu, RHO, corrections=(1.0, c_lam)).attach(body)
    world = opsim.World(integrator="physical", dt=1 / 60)
    world.add_body(body)
    x = np.asarray(world.rest_positions)
    K = linear_stiffness(world)
    ax = np.zeros(K.shape[0], bool)
    ax[0::3] = True
    u = np.zeros(K.shape[0])
    u[ax] = field(x - x.mean(axis=0))
    u[~ax] = -np.linalg.lstsq(K[np.ix_(~ax, ~ax)], K[np.ix_(~ax, ax)] @ u[ax], rcond=1e-10)[0]
    return 0.5 * u @ K @ u


@pytest.mark.parametrize("nu", [0.2, 0.45])
def test_the_volume_term_carries_its_share_of_bending_on_a_cut_cell_cylinder(nu):
    """Pure bending u_x = −κ x z of a prism with free lateral surfaces stores exactly
    ½ E κ² ∫ z² dV (uniaxial stress); without the volume term (c_λ → 0) the OP body is a ν = 0
    solid of modulus 2μ, so the volume term's share of the bending stiffness is
    (E_OP − E_OP,λ=0) / ((E − 2μ) ½ κ² ∫ z² dV), 1 in the continuum. On a 4-across lattice
    cylinder, where 2 of 3 cells are cut by the surface, the volume term read at the cut cells'
    trimmed centre fits delivered 0.81 (ν = 0.2) and 0.74 (ν = 0.45) of it
    (validate_shapes.py --bending-split, L = 0.5 m); its fit in the group's principal axes
    keeps it within 15 % of 1 at both ν."""
    r, length, h = 0.05, 0.3, 0.025
    mesh = trimesh.creation.cylinder(radius=r, height=length, sections=16)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    inertia = np.asarray(mesh.moment_inertia, float)
    z2 = 0.5 * (inertia[0, 0] + inertia[1, 1] - inertia[2, 2])  # ∫ z² dV

    def bend(xc):
        return -xc[:, 0] * xc[:, 2]

    lam, mu = fm.lame(1e4, nu)
    with_vol = _imposed_field_energy(mesh, h, nu, 1.0, bend)
    without = _imposed_field_energy(mesh, h, nu, 1e-9, bend)
    share = (with_vol - without) / ((1e4 - 2 * mu) * 0.5 * z2)
    assert abs(share - 1) < 0.15, share


def test_the_cut_cell_volume_fit_leaves_boxes_unchanged(monkeypatch):
    """``VOLUME_FIT`` changes the volume term of the groups centred on cut cells only: a box of
    whole cells keeps its energy bit for bit (so the correction factors identified on boxes
    stay valid), the cut-cell cylinder's changes."""
    rng = np.random.default_rng(11)
    noise = {}

    def x_noise(shape):
        if shape not in noise:
            noise[shape] = 1e-3 * rng.standard_normal(shape)
        return noise[shape]

    box = trimesh.creation.box(extents=(0.2, 0.1, 0.1))
    cyl = trimesh.creation.cylinder(radius=0.05, height=0.2, sections=16)
    frame = [_terms_energy(m, 0.025, 0.45, x_noise) for m in (box, cyl)]
    monkeypatch.setattr(fm, "VOLUME_FIT", "centre")
    centre = [_terms_energy(m, 0.025, 0.45, x_noise) for m in (box, cyl)]
    assert frame[0] == centre[0]
    assert abs(frame[1] / centre[1] - 1) > 1e-3


def test_the_cut_section_correction_scales_cut_cell_groups_only(monkeypatch):
    """The cut-cell section correction (``material.cut_section_factor``, identified by
    validate_shapes.py --cut-study) multiplies the spring stiffness and the volume weight of
    each group centred on a cut cell by 1 + a φ: a box of whole cells keeps its energy bit for
    bit whatever a (the box-identified factors stay valid), the cut-cell cylinder's energy is
    affine in a (each group's energy is homogeneous in its stiffness and weight), and
    explicit ``corrections=`` switch it off (they are the user's factors)."""
    rng = np.random.default_rng(5)
    noise = {}

    def x_noise(shape):
        if shape not in noise:
            noise[shape] = 1e-3 * rng.standard_normal(shape)
        return noise[shape]

    box = trimesh.creation.box(extents=(0.2, 0.1, 0.1))
    cyl = trimesh.creation.cylinder(radius=0.05, height=0.2, sections=16)
    e = {}
    for a in (0.0, 0.5, 1.0):
        monkeypatch.setattr(mm, "CUT_SECTION_A", a)
        e[a] = [_terms_energy(m, 0.025, 0.45, x_noise) for m in (box, cyl)]
    assert e[0.5][0] == e[0.0][0] == e[1.0][0]
    assert e[1.0][1] > e[0.0][1] * 1.02
    assert abs((e[0.5][1] - e[0.0][1]) / (e[1.0][1] - e[0.0][1]) - 0.5) < 1e-6

    def explicit(a):
        monkeypatch.setattr(mm, "CUT_SECTION_A", a)
        body = opsim.Body.from_mesh(cyl, spacing=0.025, oriented=False, group_radius=0.0375)
        opsim.Material(1e4, 0.45, RHO, corrections=(1.0, 1.0)).attach(body)
        w = opsim.World(integrator="physical", dt=1 / 60)
        w.add_body(body)
        x = np.asarray(w.rest_positions)
        w.positions = x + x_noise(x.shape)
        return w.energy_gradient()[0]

    assert explicit(0.0) == explicit(1.0)
    # whole cells (and cells that took an outside neighbour's share) get 1
    monkeypatch.setattr(mm, "CUT_SECTION_A", None)
    h = 0.1
    f = mm.cut_section_factor([h**3, 1.2 * h**3, 0.5 * h**3, 0.0], h, 0.45, 4.0)
    a = mm.cut_section_a(0.45, 4.0)
    assert np.allclose(f, [1.0, 1.0, 1.0 + 0.5 * a, 1.0 + a])


def test_the_cut_section_fit_is_the_least_squares_zero_of_its_training_rows():
    """cut_corrections.json's a(ν, across) = p + q/across² is the least-squares zero of the
    training bars' sag errors (each linear in a between the two runs stored), no held-out
    shape is among them (the held-out cylinder's section is 0.1 m round at h = 0.025 and
    0.0167 m), and it brings every training bar within 5 % on that linear model (from up to
    11 %)."""
    data = mm.CUT_SECTION
    rows = data["rows"]
    assert not {r["shape"] for r in rows} & {"cylinder", "bracket", "ring"}
    for r in rows:
        round_ = abs(r["semi_axes"][0] - r["semi_axes"][1]) < 1e-12
        assert not (round_ and abs(2 * r["semi_axes"][0] - 0.1) < 1e-9), r["shape"]
    assert data["across_range"] == [min(r["across"] for r in rows), max(r["across"] for r in rows)]
    for nu, pq in data["fit"].items():
        rs = [r for r in rows if f"{r['nu']:g}" == nu]
        e0 = np.array([r["sag_error"][0] for r in rs])
        s = np.array([(r["sag_error"][1] - r["sag_error"][0]) / r["trial_a"] for r in rs])
        x = np.array([1 / r["across"] ** 2 for r in rs])
        # normal equations of min Σ (e0 + s (p + q x))²
        A = np.array(
            [[np.sum(s * s), np.sum(s * s * x)], [np.sum(s * s * x), np.sum(s * s * x * x)]]
        )
        b = -np.array([np.sum(e0 * s), np.sum(e0 * s * x)])
        p, q = np.linalg.solve(A, b)
        assert len(rs) >= 4
        assert abs(p - pq["p"]) < 1e-9 and abs(q - pq["q"]) < 1e-9
        corrected = e0 + s * np.array([mm.cut_section_a(float(nu), r["across"]) for r in rs])
        assert np.all(np.abs(corrected) < 0.05), corrected
