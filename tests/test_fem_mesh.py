"""FEM of a surface mesh's own solid (opsim.fem.tet: TetGen via meshpy), verified before it
judges anything: a meshed box against the box FEM, a faceted round cylinder against beam
theory, convergence under refinement, and volume supports on a conforming cut."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from opsim import fem

E, NU, RHO, G = 1e6, 0.3, 1000.0, 1e-3


def _cylinder(radius=0.05, length=0.5, sections=16):
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation([length / 2, 0, 0])
    return m


def _box(L=0.5, b=0.05, h=0.05):
    m = trimesh.creation.box(extents=(L, b, h))
    m.apply_translation([L / 2, 0, 0])
    return m


CLAMP = (fem.Dirichlet("x_min"),)


def _sag(domain, order=2, dirichlet=CLAMP, modes=0):
    mat = fem.Material(E, NU, RHO)
    s = fem.solve_static(domain, mat, dirichlet=dirichlet, gravity=(0, 0, -G), order=order)
    sag = -fem.face_average(s.model, s.u, "x_max")[2]
    if not modes:
        return sag, None
    md = fem.solve_modal(domain, mat, modes, dirichlet=dirichlet, model=s.model)
    return sag, md.frequencies_hz[0]


@pytest.fixture(scope="module")
def cylinder_runs():
    """P1 and P2 sag on a coarse and a fine TetGen mesh of one faceted cylinder."""
    m = _cylinder()
    out = {}
    for ell in (0.05, 0.025):
        d = fem.SolidDomain(m, edge_length=ell)
        out[ell] = {
            "domain": d,
            "p2": _sag(d, modes=1),
            "p1": _sag(d, order=1)[0],
        }
    return m, out


def test_meshed_box_matches_box_fem():
    mesh = fem.SolidDomain(_box(), edge_length=0.025)
    assert mesh.volume == pytest.approx(0.5 * 0.05 * 0.05, rel=1e-12)
    s, f = _sag(mesh, modes=1)
    s_ref, f_ref = _sag(fem.BoxDomain(0.5, 0.05, 0.05, resolution=3), modes=1)
    assert s == pytest.approx(s_ref, rel=0.01)
    assert f == pytest.approx(f_ref, rel=0.01)


def test_cylinder_against_beam_theory(cylinder_runs):
    m, runs = cylinder_runs
    L = 0.5
    # section of the faceted (16-gon) solid, from the surface's inertia (divergence theorem):
    # for a prism, ∫(y² + z²) dV = 2 L I
    A = m.volume / L
    Ia = m.moment_inertia[0, 0] / (2 * L)
    q = RHO * G * A
    eb = q * L**4 / (8 * E * Ia)
    kappa = 6 * (1 + NU) / (7 + 6 * NU)  # round section (Cowper 1966)
    timo = eb + q * L**2 / (2 * kappa * E / (2 * (1 + NU)) * A)
    f_eb = 1.8751040687**2 / (2 * np.pi) * np.sqrt(E * Ia / (RHO * A * L**4))
    sag, f = runs[0.025]["p2"]
    # shear makes it softer than Euler–Bernoulli; the clamped face (no warping) makes it a
    # little stiffer than Timoshenko
    assert eb < sag < timo
    assert sag == pytest.approx(timo, rel=0.025)
    # shear and rotary inertia lower the frequency below Euler–Bernoulli (L/d = 5 here)
    assert f < f_eb
    assert f == pytest.approx(f_eb, rel=0.025)


def test_convergence_under_refinement(cylinder_runs):
    _, runs = cylinder_runs
    coarse, fine = runs[0.05], runs[0.025]
    assert fine["domain"].mesh.t.shape[1] > 4 * coarse["domain"].mesh.t.shape[1]
    # P2 is converged to 1 % already on the coarse mesh...
    assert coarse["p2"][0] == pytest.approx(fine["p2"][0], rel=0.01)
    assert coarse["p2"][1] == pytest.approx(fine["p2"][1], rel=0.01)
    # ...while locking P1 approaches the same limit from below, its error shrinking
    e_coarse = 1 - coarse["p1"] / fine["p2"][0]
    e_fine = 1 - fine["p1"] / fine["p2"][0]
    assert 0 < e_fine < 0.5 * e_coarse


def test_volume_support_on_conforming_cut():
    """Clamping the DOFs of the region x <= c of a box, meshed to conform to x = c, is the box
    [c, L] clamped on its face."""
    c = 0.1
    root = fem.HalfSpace((c, 0, 0), (1, 0, 0))
    dom = fem.SolidDomain(_box(), edge_length=0.025, cuts=[root])
    assert dom.volume == pytest.approx(dom.surface_volume, rel=1e-12)
    mat = fem.Material(E, NU, RHO)
    s = fem.solve_static(dom, mat, dirichlet=[fem.Dirichlet(region=root)], gravity=(0, 0, -G))
    ref = fem.BoxDomain(0.5 - c, 0.05, 0.05, resolution=3, origin=(c, -0.025, -0.025))
    sr = fem.solve_static(ref, mat, gravity=(0, 0, -G))
    sag = fem.face_average(s.model, s.u, "x_max")[2]
    assert sag == pytest.approx(fem.face_average(sr.model, sr.u, "x_max")[2], rel=0.01)
    # the region average over the whole free part is the reference's volume average
    free = fem.HalfSpace((c, 0, 0), (-1, 0, 0))
    assert fem.region_volume(s.model, free) == pytest.approx(0.4 * 0.05 * 0.05, rel=1e-9)
    whole = fem.region_average(sr.model, sr.u, lambda x: np.ones(x.shape[1], bool))
    assert fem.region_average(s.model, s.u, free)[2] == pytest.approx(whole[2], rel=0.01)


def test_cut_surface_conforms_and_keeps_volume():
    m = _cylinder(sections=12)
    v, f, loops = fem.cut_surface(m.vertices, m.faces, (0.13, 0, 0), (1, 0, 0))
    # each of the 12 side rectangles is two triangles: cut at its long edge and its diagonal
    assert len(loops) == 1 and len(loops[0]) == 24
    assert np.allclose(v[loops[0], 0], 0.13, atol=1e-15)
    cut = trimesh.Trimesh(v, f, process=False)
    assert cut.is_watertight
    assert cut.volume == pytest.approx(m.volume, rel=1e-12)
    # no face crosses the plane
    s = v[f, 0] - 0.13
    assert not np.any((s.max(axis=1) > 1e-12) & (s.min(axis=1) < -1e-12))


def test_bad_input_is_refused():
    box = _box()
    with pytest.raises(ValueError, match="surface"):
        fem.SolidDomain((box.vertices, box.faces[:-1]))  # open
    with pytest.raises(ValueError, match="edge_length"):
        fem.SolidDomain(box, edge_length=-1.0)
    with pytest.raises(ValueError, match="quality"):
        fem.SolidDomain(box, quality=1.0)
    with pytest.raises(ValueError, match="cuts"):
        fem.SolidDomain(box, cuts=["x"])
    with pytest.raises(ValueError, match="vertex"):  # plane through the box's corners
        fem.SolidDomain(box, cuts=[fem.HalfSpace((0.5, 0, 0), (1, 0, 0))])
    with pytest.raises(ValueError, match="crosses"):
        fem.SolidDomain(
            box,
            cuts=[fem.HalfSpace((0.2, 0, 0), (1, 0, 0)), fem.HalfSpace((0, 0, 0.01), (0, 0, 1))],
        )
    with pytest.raises(ValueError, match="normal"):
        fem.HalfSpace((0, 0, 0), (0, 0, 0))
    dom = fem.SolidDomain(box)
    mat = fem.Material(E, NU, RHO)
    with pytest.raises(ValueError, match="region"):
        fem.solve_static(dom, mat, dirichlet=[fem.Dirichlet(region=lambda x: x[0])])
    with pytest.raises(ValueError, match="region"):
        fem.solve_static(dom, mat, dirichlet=[fem.Dirichlet(region=lambda x: x[0] < -1)])


def test_held_out_tables_in_docs_match_the_json():
    """docs/calibration.md "Held-out shapes" quotes benchmarks/validate_shapes.py --table."""
    import importlib.util
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(
        "validate_shapes", root / "benchmarks/validate_shapes.py"
    )
    vs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(vs)
    data = json.loads((root / "benchmarks/results/validate_shapes.json").read_text())
    doc = (root / "docs/calibration.md").read_text()
    section = doc[doc.index("## Held-out shapes") :]
    for line in vs.markdown(data).splitlines():
        if line.startswith("| ") and "---" not in line:
            assert line in section, f"docs/calibration.md lacks the row: {line}"
    assert data["commit"] in section
    # the support rule's identification (--support-study) and the blue-noise seed scatter
    support = json.loads((root / "benchmarks/results/validate_shapes_support.json").read_text())
    for r in support["rows"]:
        assert vs.support_row(r) in section, f"docs/calibration.md lacks the row: {r}"
    check = json.loads((root / "benchmarks/results/validate_shapes_rule_check.json").read_text())
    for r in check["rows"]:
        assert vs.rule_check_row(r) in section, f"docs/calibration.md lacks the row: {r}"
    diag = json.loads((root / "benchmarks/results/validate_shapes_seed_diagnosis.json").read_text())
    for r in diag["rows"]:
        assert vs.seed_diagnosis_row(r) in section, f"docs/calibration.md lacks the row: {r}"
    # the cut-cell section correction's identification (--cut-study), on training bars only
    cut = json.loads((root / "python/opsim/material/cut_corrections.json").read_text())
    for r in cut["rows"]:
        assert vs.cut_row(r) in section, f"docs/calibration.md lacks the row: {r}"
    for nu, pq in cut["fit"].items():
        row = vs.cut_fit_row(float(nu), pq)
        assert row in section, f"docs/calibration.md lacks the row: {row}"
    for name in ("validate_shapes_seeds.json", "validate_shapes_seeds_lloyd6.json"):
        for r in json.loads((root / "benchmarks/results" / name).read_text())["rows"]:
            row = vs.seed_row(r)
            assert row in section, f"docs/calibration.md lacks the {name} row: {row}"
    # the cross-checks (one pinned layer; c = 1): their main tables are quoted too
    for name in (
        "validate_shapes_1layer.json",
        "validate_shapes_c1.json",
        "validate_shapes_cut30.json",
        "validate_shapes_quick_1layer.json",
        "validate_shapes_quick_1layer_cut.json",
    ):
        other = json.loads((root / "benchmarks/results" / name).read_text())
        for line in vs.markdown_compact(other).splitlines()[2:]:
            assert line in section, f"docs/calibration.md lacks the {name} row: {line}"

    # the bending split (validate_shapes.py --bending-split): the diagnosis with the centre
    # fit (bar and lattice cylinders), the amplification probes, and the before/after table
    def load(name):
        return json.loads((root / "benchmarks/results" / name).read_text())["rows"]

    centre = load("validate_shapes_bending_centre.json")
    diagnosis = [r for r in centre if r["shape"] in ("bar", "cylinder")]
    diagnosis = [r for r in diagnosis if r.get("sampling", "lattice") == "lattice"]
    for name, rows in (
        ("validate_shapes_bending_centre.json", diagnosis),
        ("validate_shapes_bending_cut30.json", load("validate_shapes_bending_cut30.json")),
        ("validate_shapes_bending_cut1e+12.json", load("validate_shapes_bending_cut1e+12.json")),
    ):
        for r in rows:
            row = vs.bending_row(r)
            assert row in section, f"docs/calibration.md lacks the {name} row: {row}"
    after = load("validate_shapes_bending.json")
    assert len(after) == len(centre)
    for b, a in zip(centre, after):
        key = ("shape", "sampling", "across", "nu", "mode")
        assert [b.get(k) for k in key] == [a.get(k) for k in key]
        row = (
            f"| {a['shape']} | {a.get('sampling', 'lattice')} | {a['across']} | {a['nu']} | "
            f"{a['mode']} | {b['total']:.3f} | {a['total']:.3f} | {a['shear_part']:.3f} | "
            f"{b['volume_share']:.3f} | {a['volume_share']:.3f} |"
        )
        assert row in section, f"docs/calibration.md lacks the before/after row: {row}"


def _validate_shapes():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks/validate_shapes.py"
    spec = importlib.util.spec_from_file_location("validate_shapes", path)
    vs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(vs)
    return vs


def test_lattice_cylinder_at_4_across_matches_the_fem_of_its_mesh():
    """The issue's check on one small case: a Material on a 4-across lattice cylinder
    (16-gon, 240 particles, ν = 0.2; two layers pinned) against P2 FEM of the mesh's own solid
    (TetGen, clamped where the pinned block clamps, probed at the tip particles): sag and first
    frequency within 5 % (validate_shapes.json: +2.3 %, −1.2 %; before the support was
    reconciled +16.9 %, −8.0 %)."""
    import math

    vs = _validate_shapes()
    shape = vs.cylinder_shape()
    h, E_, nu = shape["thin"] / 4, 1e4, 0.2
    op, (tip_x, tip_m) = vs.op_linear(shape, h, "lattice", E_, nu, static=False)
    ref = vs.fem_linear(shape, nu, h, levels=(2,))
    sag = vs.fem_sag_at(ref, tip_x, tip_m)[0] / E_
    assert abs(op["sag_hessian"] / sag - 1) < 0.05, op["sag_hessian"] / sag - 1
    f = ref["f_E1"] * math.sqrt(E_)
    assert abs(op["frequency_hz"] / f - 1) < 0.05, op["frequency_hz"] / f - 1


def test_the_support_plane_follows_where_the_pinned_particles_are():
    """benchmarks/validate_shapes.py's support rule (``support_depth``): one pinned layer
    clamps on its mass centroid (h/2 on a flat end), two layers at the midpoint of the two
    layers' centroids plus the offset identified on the training shapes. On a flat lattice
    end the centroids are the layer centres (h/2, 3h/2); on the ring's curved end the cut cells
    put them at the centroids of the solid's own slabs (checked against a Monte Carlo integral
    of the mesh's solid), so the plane lies deeper than on a flat end. A ν outside the
    identified range is refused, not extrapolated."""
    import numpy as np

    import opsim
    from opsim.geometry.sampling import contains

    vs = _validate_shapes()
    h = 0.025
    bar = vs.bar_shape()
    body = opsim.Body.from_mesh(bar["mesh"], spacing=h, oriented=False, group_radius=1.5 * h)
    x, m = np.asarray(body.positions), np.asarray(body.masses)
    one, two = vs.support(bar, h, 1)[0](x), vs.support(bar, h, 2)[0](x)
    assert abs(vs.support_depth(bar, h, x, m, one, 0.2, layers=1) - 0.5 * h) < 1e-9
    for nu in (0.2, 0.3, 0.45):
        d = vs.support_depth(bar, h, x, m, two, nu)
        assert abs(d - (1.0 + vs.clamp_offset(nu)) * h) < 1e-9
    with pytest.raises(ValueError, match="nu"):
        vs.clamp_offset(0.1)

    ring = vs.ring_shape()
    body = opsim.Body.from_mesh(ring["mesh"], spacing=h, oriented=False, group_radius=1.5 * h)
    x, m = np.asarray(body.positions), np.asarray(body.masses)
    pinned = vs.support(ring, h, 2)[0](x)
    s = x[:, 0] + 0.25
    got = vs.layer_centroids(s, m, pinned, h, 2)
    rng = np.random.default_rng(7)
    p = np.array([-0.25, -0.17, -0.05]) + rng.random((400_000, 3)) * np.array([0.05, 0.34, 0.1])
    p = p[contains(ring["mesh"], p)]
    sp_ = p[:, 0] + 0.25
    for i in range(2):
        ref = sp_[(sp_ >= i * h) & (sp_ < (i + 1) * h)].mean()
        assert abs(got[i] - ref) < 0.05 * h, (i, got[i] / h, ref / h)
    assert got[0] > 0.6 * h  # a thin cap: its centroid sits deep in its slab
    assert vs.support_depth(ring, h, x, m, pinned, 0.2) > (1.05 + vs.clamp_offset(0.2)) * h
