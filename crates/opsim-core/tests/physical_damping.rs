//! Rayleigh damping C = a₀ M + a₁ K of the physical integrator (`docs/theory.md` §6.2,
//! "Rayleigh damping"), against the modal result for a linear system: a mode of angular
//! frequency ω decays by exp(−2πζ/√(1−ζ²)) per cycle with ζ = a₀/(2ω) + a₁ω/2. The stiffness
//! part must leave rigid motion alone (it is a dashpot on each spring's residual in its frame),
//! the mass part damps it at its rate, and neither moves the static equilibrium.

mod common;
use common::*;
use opsim_core::settings::{
    Acceleration, Integrator, Params, PhysicalParams, Rayleigh, Scheme, StaticOptions,
};
use opsim_core::shape_match::Mode;
use opsim_core::world::World;
use opsim_core::Vec3;

const K: f64 = 3e5;
const H: f64 = 0.01;

fn params(dt: f64, rounds: usize, scheme: Scheme, ray: Rayleigh, g: Vec3) -> Params {
    Params {
        dt,
        iterations: rounds,
        gravity: g,
        integrator: Integrator::Physical,
        physical: PhysicalParams {
            scheme,
            acceleration: Acceleration::Anderson { depth: 5 },
            ..PhysicalParams::default()
        },
        rayleigh: ray,
        ..Params::default()
    }
}

/// A 10×3×3 cantilever (first layer pinned), k = 3e5 1/s².
fn cantilever(p: Params) -> World {
    let mut w = World::new(p).unwrap();
    w.set_threads(1).unwrap();
    let mut spec = lattice_body([10, 3, 3], H, Vec3::zeros(), false, Mode::Rigid);
    for (i, x) in spec.positions.iter().enumerate() {
        spec.pinned[i] = x.x < H;
    }
    spec.stiffness = Some(vec![K]);
    w.add_body(&spec).unwrap();
    w
}

fn tip(w: &World, axis: usize) -> f64 {
    let p = w.particles();
    let idx: Vec<usize> = (0..w.len()).filter(|&i| p.x_rest[i].x > 9.0 * H).collect();
    idx.iter()
        .map(|&i| p.x[i][axis] - p.x_rest[i][axis])
        .sum::<f64>()
        / idx.len() as f64
}

/// Peaks (time, value) of the positive half-waves of `s`: between two up-crossings of zero
/// (the higher modes' ripples cannot cross it where the first mode's slope is steep), the
/// largest sample refined by a parabola through it and its neighbours.
fn peaks(s: &[f64], dt: f64) -> Vec<(f64, f64)> {
    let up: Vec<usize> = (1..s.len())
        .filter(|&i| s[i - 1] < 0.0 && s[i] >= 0.0)
        .collect();
    let mut out = Vec::new();
    for w in up.windows(2) {
        let i = (w[0]..w[1]).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap();
        let (a, b, c) = (s[i - 1], s[i], s[i + 1]);
        let den = a - 2.0 * b + c;
        let d = if den != 0.0 { 0.5 * (a - c) / den } else { 0.0 };
        out.push(((i as f64 + d) * dt, b - 0.25 * (a - c) * d));
    }
    out
}

/// Free vibration after an initial velocity of shape `v(x_rest)`, no gravity: the damped
/// period and the mean amplitude ratio per cycle of the tip's `axis` displacement, skipping
/// the first `skip` peaks (the higher modes the start excites).
fn decay(ray: Rayleigh, dt: f64, steps: usize, axis: usize, skip: usize) -> (f64, f64) {
    let mut w = cantilever(params(dt, 60, Scheme::Midpoint, ray, Vec3::zeros()));
    let v: Vec<Vec3> = w
        .particles()
        .x_rest
        .iter()
        .map(|p| {
            let s = p.x / (10.0 * H);
            if axis == 2 {
                Vec3::new(0.0, 0.0, 0.05 * s * s)
            } else {
                Vec3::new(0.002 * s, 0.0, 0.0)
            }
        })
        .collect();
    w.set_velocities(v).unwrap();
    let mut s = Vec::with_capacity(steps);
    for _ in 0..steps {
        w.step(1).unwrap();
        s.push(tip(&w, axis));
    }
    let pk = peaks(&s, dt);
    let pk = &pk[skip..];
    assert!(pk.len() >= 3, "{} peaks", pk.len());
    let n = (pk.len() - 1) as f64;
    let period = (pk[pk.len() - 1].0 - pk[0].0) / n;
    let ratio = (pk[pk.len() - 1].1 / pk[0].1).powf(1.0 / n);
    (period, ratio)
}

/// ζ from the amplitude ratio per cycle (the logarithmic decrement δ = −ln r).
fn zeta_of(ratio: f64) -> f64 {
    let d = -ratio.ln();
    d / (4.0 * std::f64::consts::PI.powi(2) + d * d).sqrt()
}

fn ratio_of(zeta: f64) -> f64 {
    (-2.0 * std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp()
}

/// The bending mode's decay per cycle matches exp(−2πζ/√(1−ζ²)), ζ = a₀/(2ω) + a₁ω/2, for
/// the stiffness part, the mass part and both; without damping it keeps its amplitude.
#[test]
fn first_mode_decays_at_the_rayleigh_ratio() {
    let dt = 1.0 / 600.0;
    let steps = 700;
    let (t0, r0) = decay(Rayleigh::default(), dt, steps, 2, 1);
    let omega = 2.0 * std::f64::consts::PI / t0;
    // ω h ≈ 0.1: the midpoint scheme is then within ~0.1 % of the continuous oscillator.
    assert!(omega * dt < 0.15, "ω h = {}", omega * dt);
    assert!((r0 - 1.0).abs() < 2e-3, "undamped amplitude ratio {r0}");
    for (a0, a1) in [
        (0.0, 2.0 * 0.03 / omega),
        (2.0 * 0.03 * omega, 0.0),
        (0.02 * omega, 0.02 / omega),
    ] {
        let ray = Rayleigh {
            mass: a0,
            stiffness: a1,
        };
        let (td, r) = decay(ray, dt, steps, 2, 1);
        // ω from the damped period of this run: ω = ω_d/√(1−ζ²), solved by iteration.
        let wd = 2.0 * std::f64::consts::PI / td;
        let mut z: f64 = 0.0;
        for _ in 0..20 {
            let w = wd / (1.0 - z * z).sqrt();
            z = a0 / (2.0 * w) + a1 * w / 2.0;
        }
        let expect = ratio_of(z);
        eprintln!(
            "a0 = {a0:.4}, a1 = {a1:.3e}: ratio per cycle {r:.5} (ζ {:.5}), expected {expect:.5} \
             (ζ {z:.5})",
            zeta_of(r)
        );
        assert!(
            (r - expect).abs() < 0.03 * (1.0 - expect),
            "a0 = {a0}, a1 = {a1}: ratio per cycle {r}, expected {expect} (ζ = {z}, measured \
             {})",
            zeta_of(r)
        );
        assert!(
            (zeta_of(r) / z - 1.0).abs() < 0.02,
            "ζ {} against {z}",
            zeta_of(r)
        );
    }
}

/// Stiffness-proportional damping damps a higher mode more, in the ratio of the frequencies
/// (ζ = a₁ω/2); mass-proportional damping the other way round (ζ = a₀/(2ω)).
#[test]
fn higher_modes_damp_more_with_the_stiffness_part() {
    let dt = 1.0 / 2400.0;
    let (tb, _) = decay(Rayleigh::default(), 1.0 / 600.0, 400, 2, 1);
    let (ta, _) = decay(Rayleigh::default(), dt, 300, 0, 1);
    let (wb, wa) = (
        2.0 * std::f64::consts::PI / tb,
        2.0 * std::f64::consts::PI / ta,
    );
    assert!(wa > 3.0 * wb, "axial {wa} rad/s, bending {wb} rad/s");
    let a1 = 2.0 * 0.01 / wb;
    let ray = Rayleigh {
        mass: 0.0,
        stiffness: a1,
    };
    let (_, rb) = decay(ray, 1.0 / 600.0, 700, 2, 1);
    let (_, ra) = decay(ray, dt, 300, 0, 1);
    let (zb, za) = (zeta_of(rb), zeta_of(ra));
    eprintln!(
        "bending ω {wb:.2} ζ {zb:.5}, axial ω {wa:.2} ζ {za:.5} (a₁ω/2 = {:.5}): ζ ratio {:.4}, \
         ω ratio {:.4}",
        a1 * wa / 2.0,
        za / zb,
        wa / wb
    );
    assert!(
        (za / zb / (wa / wb) - 1.0).abs() < 0.05,
        "ζ axial / bending = {} against ω ratio {}",
        za / zb,
        wa / wb
    );
    assert!((za / (a1 * wa / 2.0) - 1.0).abs() < 0.05, "axial ζ {za}");
}

fn free_cube(ray: Rayleigh, scheme: Scheme, rounds: usize, dt: f64) -> World {
    let mut w = World::new(params(dt, rounds, scheme, ray, Vec3::zeros())).unwrap();
    w.set_threads(1).unwrap();
    let mut spec = lattice_body([4, 4, 4], H, Vec3::new(0.3, -0.2, 0.1), false, Mode::Rigid);
    spec.stiffness = Some(vec![K]);
    w.add_body(&spec).unwrap();
    w
}

/// Best-fit rotation of the particles from their rest positions (polar factor of
/// Σ (x − c)(x̄ − c̄)ᵀ).
fn body_rotation(w: &World) -> opsim_core::Mat3 {
    let p = w.particles();
    let n = w.len() as f64;
    let c = p.x.iter().sum::<Vec3>() / n;
    let c0 = p.x_rest.iter().sum::<Vec3>() / n;
    let a =
        p.x.iter()
            .zip(&p.x_rest)
            .map(|(x, r)| (x - c) * (r - c0).transpose())
            .sum::<opsim_core::Mat3>();
    let svd = a.svd(true, true);
    svd.u.unwrap() * svd.v_t.unwrap()
}

/// A spinning free body keeps its angular momentum and its rotation with a₁ > 0 (the
/// dashpots act on the residuals in their frames; a dashpot a₁ K v with K fixed at the rest
/// shape would brake the rotation once the body has turned), and loses its angular momentum
/// at the rate a₀ with the mass part.
#[test]
fn rigid_rotation_is_not_damped_by_the_stiffness_part() {
    let spin = Vec3::new(0.3, 2.0, -1.0);
    let run = |ray: Rayleigh, steps: usize| {
        let mut w = free_cube(ray, Scheme::Midpoint, 100, 1.0 / 600.0);
        let c = w.particles().x.iter().sum::<Vec3>() / w.len() as f64;
        let v = w
            .particles()
            .x
            .iter()
            .map(|x| spin.cross(&(x - c)))
            .collect();
        w.set_velocities(v).unwrap();
        let l0 = w.angular_momentum();
        w.step(steps).unwrap();
        (l0, w.angular_momentum(), w)
    };
    // 300 steps of 1/600 s turn the body by 1.1 rad; ζ = a₁ω/2 ≥ 0.1 for its elastic modes.
    let (u0, u1, wu) = run(Rayleigh::default(), 300);
    let (l0, l1, w) = run(
        Rayleigh {
            mass: 0.0,
            stiffness: 0.005,
        },
        300,
    );
    let drift = |a: Vec3, b: Vec3| (b - a).norm() / a.norm();
    // Midpoint conserves L up to the solve's tolerance (the same with and without damping).
    assert!(drift(u0, u1) < 1e-6, "undamped drift {:e}", drift(u0, u1));
    assert!(
        drift(l0, l1) < 1e-6 && drift(u1, l1) < 1e-7,
        "L {l0:?} -> {l1:?} (drift {:e}, undamped {:e})",
        drift(l0, l1),
        drift(u0, u1)
    );
    let turn = (body_rotation(&w) - body_rotation(&wu)).norm();
    // (What differs is the midpoint scheme's own O(h²) ringing of a body started rigidly,
    // which the damped run dissipates: 6e-3 at dt = 1/60, 3e-5 here.)
    assert!(
        turn < 1e-4,
        "damped and undamped rotations differ by {turn:e}"
    );
    let a0 = 0.5;
    let (l0, l1, _) = run(
        Rayleigh {
            mass: a0,
            stiffness: 0.0,
        },
        300,
    );
    let expect = (-a0 * 0.5).exp();
    assert!(
        (l1.norm() / l0.norm() / expect - 1.0).abs() < 0.01,
        "|L| ratio {} against exp(−a₀ t) = {expect}",
        l1.norm() / l0.norm()
    );
}

/// A translating free body keeps its velocity with a₁ > 0, and with a₀ loses it exactly as
/// the scheme's linear recursion says (the direct global step is exact for translations).
#[test]
fn translation_is_damped_only_by_the_mass_part() {
    let v0 = Vec3::new(0.4, -0.1, 0.2);
    let h = 1.0 / 60.0;
    for scheme in [Scheme::ImplicitEuler, Scheme::Midpoint] {
        for (a0, a1) in [(0.0, 0.0), (0.0, 0.05), (0.7, 0.0), (0.7, 0.05)] {
            let ray = Rayleigh {
                mass: a0,
                stiffness: a1,
            };
            let mut w = free_cube(ray, scheme, 60, 1.0 / 60.0);
            w.set_velocities(vec![v0; w.len()]).unwrap();
            let n = 20;
            w.step(n).unwrap();
            let per_step = match scheme {
                Scheme::ImplicitEuler => 1.0 / (1.0 + a0 * h),
                Scheme::Midpoint => (1.0 - 0.5 * a0 * h) / (1.0 + 0.5 * a0 * h),
            };
            let expect = v0 * per_step.powi(n as i32);
            for v in &w.particles().v {
                assert!(
                    (v - expect).norm() < 1e-8 * v0.norm(),
                    "{scheme:?} a0 = {a0}, a1 = {a1}: {v:?} against {expect:?}"
                );
            }
        }
    }
}

/// Damping leaves the static equilibrium where it is: a damped cantilever settles to the
/// static solve's sag (both schemes, 10 rounds), and sooner than an undamped one.
#[test]
fn steady_sag_is_unchanged_by_damping() {
    let g = Vec3::new(0.0, 0.0, -9.81);
    let mut st = cantilever(params(
        1.0 / 60.0,
        10,
        Scheme::ImplicitEuler,
        Rayleigh::default(),
        g,
    ));
    st.solve_static(&StaticOptions {
        tol: 1e-12,
        max_iterations: 5000,
        ..StaticOptions::default()
    })
    .unwrap();
    let sag = tip(&st, 2);
    for scheme in [Scheme::ImplicitEuler, Scheme::Midpoint] {
        let ray = Rayleigh {
            mass: 1.0,
            stiffness: 0.01,
        };
        let mut w = cantilever(params(1.0 / 60.0, 10, scheme, ray, g));
        w.step(300).unwrap();
        let s = tip(&w, 2);
        assert!(
            (s / sag - 1.0).abs() < 1e-6,
            "{scheme:?}: settled {s} against static {sag}"
        );
    }
}

/// The direct step's factor depends on a₁ (and a₀ through 1/h² + a₀/h): changing the damping
/// between steps gives the trajectory of a world built with the new damping from that state
/// (up to the frames' warm starts: 1e-9 of the sag, where a stale factor is off by percent).
#[test]
fn a_damping_change_refactors() {
    let g = Vec3::new(0.0, 0.0, -9.81);
    let d1 = Rayleigh {
        mass: 0.0,
        stiffness: 0.002,
    };
    let d2 = Rayleigh {
        mass: 0.3,
        stiffness: 0.01,
    };
    let fresh_from = |a: &World, ray: Rayleigh| {
        let mut b = cantilever(params(1.0 / 60.0, 10, Scheme::Midpoint, ray, g));
        b.set_positions(a.particles().x.clone()).unwrap();
        b.set_velocities(a.particles().v.clone()).unwrap();
        b
    };
    let diff = |a: &World, b: &World| {
        a.particles()
            .x
            .iter()
            .zip(&b.particles().x)
            .map(|(p, q)| (p - q).norm())
            .fold(0.0, f64::max)
    };
    let mut a = cantilever(params(1.0 / 60.0, 10, Scheme::Midpoint, d1, g));
    a.step(5).unwrap();
    let sag = -tip(&a, 2);
    for ray in [d2, Rayleigh::default(), d1] {
        let mut b = fresh_from(&a, ray);
        // The same steps with the old factor would be this far off:
        let mut stale = fresh_from(&a, a.params().rayleigh);
        a.update_params(|p| p.rayleigh = ray).unwrap();
        a.step(5).unwrap();
        b.step(5).unwrap();
        stale.step(5).unwrap();
        assert!(
            diff(&a, &b) < 1e-9 * sag,
            "{ray:?}: {:e} of {sag:e}",
            diff(&a, &b)
        );
        assert!(
            diff(&stale, &b) > 1e-3 * sag,
            "{ray:?}: {:e}",
            diff(&stale, &b)
        );
    }
}

/// Bad coefficients are refused with the argument's name, the world unchanged; the damped
/// step is bit-identical on 1 and 2 threads.
#[test]
fn bad_damping_is_refused_and_threads_agree() {
    let g = Vec3::new(0.0, 0.0, -9.81);
    let mut w = cantilever(params(
        1.0 / 60.0,
        10,
        Scheme::Midpoint,
        Rayleigh::default(),
        g,
    ));
    for (m, s, name) in [
        (-1.0, 0.0, "rayleigh_mass"),
        (f64::NAN, 0.0, "rayleigh_mass"),
        (0.0, -1e-3, "rayleigh_stiffness"),
        (0.0, f64::INFINITY, "rayleigh_stiffness"),
    ] {
        let e = w
            .update_params(|p| {
                p.rayleigh = Rayleigh {
                    mass: m,
                    stiffness: s,
                }
            })
            .unwrap_err();
        assert!(e.to_string().starts_with(name), "{e}");
        assert_eq!(w.params().rayleigh, Rayleigh::default());
    }
    assert!(Rayleigh::from_ratio(-0.1, 10.0)
        .unwrap_err()
        .to_string()
        .starts_with("damping_ratio"));
    let r = Rayleigh::from_ratio(0.05, 20.0).unwrap();
    assert!((r.stiffness * 20.0 / 2.0 - 0.05).abs() < 1e-15 && r.mass == 0.0);
    let ray = Rayleigh {
        mass: 0.5,
        stiffness: 0.004,
    };
    let run = |threads: usize| {
        let mut w = cantilever(params(1.0 / 60.0, 10, Scheme::Midpoint, ray, g));
        w.set_threads(threads).unwrap();
        w.step(8).unwrap();
        state_bits(&w)
    };
    assert_eq!(run(1), run(2));
}
