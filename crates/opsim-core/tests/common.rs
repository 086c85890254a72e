//! Helpers shared by the integration tests.
#![allow(dead_code)]

use opsim_core::contact::colliders::ColliderShape;
use opsim_core::physical::affine::{AffineKind, AffineTerm};
use opsim_core::settings::Params;
use opsim_core::shape_match::Mode;
use opsim_core::state::{BodySpec, GroupSpec};
use opsim_core::world::World;
use opsim_core::{Mat3, Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn rand_vec(r: &mut ChaCha8Rng, s: f64) -> Vec3 {
    Vec3::new(r.gen_range(-s..s), r.gen_range(-s..s), r.gen_range(-s..s))
}

pub fn rand_quat(r: &mut ChaCha8Rng) -> Quat {
    // Uniform on SO(3): normalised Gaussian 4-vector (Box–Muller).
    let mut g = [0.0; 4];
    for v in g.iter_mut() {
        let u1: f64 = r.gen_range(1e-12..1.0);
        let u2: f64 = r.gen_range(0.0..1.0);
        *v = (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos();
    }
    Quat::from_quaternion(nalgebra::Quaternion::new(g[0], g[1], g[2], g[3]))
}

pub fn rand_mat(r: &mut ChaCha8Rng) -> Mat3 {
    Mat3::from_fn(|_, _| r.gen_range(-1.0..1.0))
}

/// Cubic lattice of nx × ny × nz particles, spacing h, lower corner at `origin`.
pub fn lattice(n: [usize; 3], h: f64, origin: Vec3) -> Vec<Vec3> {
    let mut out = Vec::new();
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                out.push(origin + Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h);
            }
        }
    }
    out
}

/// A lattice body with 27-member implicit groups.
pub fn lattice_body(n: [usize; 3], h: f64, origin: Vec3, oriented: bool, mode: Mode) -> BodySpec {
    let pos = lattice(n, h, origin);
    let np = pos.len();
    let edges = opsim_core::neighbors::radius_edges(&pos, 1.75 * h).unwrap();
    BodySpec {
        masses: vec![1000.0 * h * h * h; np],
        pinned: vec![false; np],
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); np],
        oriented,
        groups: GroupSpec::Implicit(edges),
        mode,
        beta: 0.5,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: None,
        positions: pos,
    }
}

pub fn world(dt: f64, iterations: usize, gravity: Vec3) -> World {
    World::new(Params {
        dt,
        iterations,
        gravity,
        ..Params::default()
    })
    .unwrap()
}

/// Acceleration a of the least-squares fit s(t) = s0 + v0 t + a t²/2 to `samples` (t, s).
pub fn fitted_acceleration(samples: &[(f64, f64)]) -> f64 {
    let m = samples.len() as f64;
    let (mut st, mut st2, mut st3, mut st4) = (0.0, 0.0, 0.0, 0.0);
    let (mut sy, mut sty, mut st2y) = (0.0, 0.0, 0.0);
    for &(t, y) in samples {
        st += t;
        st2 += t * t;
        st3 += t * t * t;
        st4 += t * t * t * t;
        sy += y;
        sty += t * y;
        st2y += t * t * y;
    }
    let a = nalgebra::Matrix3::new(m, st, st2, st, st2, st3, st2, st3, st4);
    let coef = a.lu().solve(&Vec3::new(sy, sty, st2y)).unwrap();
    2.0 * coef.z
}

/// The bits of every position and velocity of `w`: for comparing runs bit for bit.
pub fn state_bits(w: &World) -> Vec<u64> {
    let p = w.particles();
    p.x.iter()
        .chain(&p.v)
        .flat_map(|v| v.iter().map(|c| c.to_bits()).collect::<Vec<_>>())
        .collect()
}

/// Puts `b` (centre `c` of its rest lattice, spacing `h`) on a ramp rotated by `rot` about y
/// (normal rot·z, descending along rot·x), 1.5 m up the slope, and steps `w` 120 times at 1/60 s,
/// calling `check` after each step. Returns the acceleration along the slope fitted over
/// 0.4–1.0 s and how far the bottom layer slid from 0.5 s to 2 s.
pub fn slide_on_ramp(
    w: &mut World,
    mut b: BodySpec,
    rot: Quat,
    c: Vec3,
    h: f64,
    check: impl Fn(&World),
) -> (f64, f64) {
    let n = rot * Vec3::z();
    let down = rot * Vec3::x();
    for x in b.positions.iter_mut() {
        *x = rot * (*x - c) + n * (1.5 * h) - down * 1.5;
    }
    w.add_body(&b).unwrap();
    let along = |w: &World, bottom: bool| {
        let x = &w.particles().x;
        let sel: Vec<&Vec3> = x.iter().filter(|p| !bottom || p.dot(&n) < h).collect();
        sel.iter().map(|p| p.dot(&down)).sum::<f64>() / sel.len() as f64
    };
    let start = along(w, false);
    let mut samples = Vec::new();
    let mut settled = 0.0;
    for s in 1..=120 {
        w.step(1).unwrap();
        check(w);
        if (24..=60).contains(&s) {
            samples.push((s as f64 / 60.0, along(w, false) - start));
        }
        if s == 30 {
            settled = along(w, true);
        }
    }
    (fitted_acceleration(&samples), along(w, true) - settled)
}

/// Volume terms (`physical::affine`) on every group: the least-squares linear fit
/// b_j = m_j Q⁻¹ q_j (q_j = x̄_j − c̄, Q = Σ m q qᵀ) and w = 3 λ V with λ = `lam` Pa, V = h³ —
/// the form `opsim.Material` gives a body with ν > 0. Groups whose Q is singular get none.
pub fn volume_terms(w: &World, h: f64, lam: f64) -> Vec<AffineTerm> {
    let g = w.groups();
    let p = w.particles();
    let mut out = Vec::new();
    for k in 0..g.len() {
        let mem: Vec<usize> = g.range(k).map(|m| g.members[m] as usize).collect();
        let mk: f64 = mem.iter().map(|&i| p.weight[i]).sum();
        let c = mem
            .iter()
            .fold(Vec3::zeros(), |s, &i| s + p.weight[i] * p.x_rest[i])
            / mk;
        let q = mem.iter().fold(Mat3::zeros(), |s, &i| {
            let d = p.x_rest[i] - c;
            s + p.weight[i] * d * d.transpose()
        });
        let Some(qi) = q.try_inverse() else { continue };
        if q.determinant() < 1e-6 * q.norm().powi(3) {
            continue;
        }
        out.push(AffineTerm {
            group: k,
            kind: AffineKind::Volume,
            metric: Mat3::identity() * (3.0 * lam * h * h * h),
            b: mem
                .iter()
                .map(|&i| p.weight[i] * (qi * (p.x_rest[i] - c)))
                .collect(),
        });
    }
    out
}

/// Deterministic uniform numbers in [−0.5, 0.5).
pub struct Lcg(pub u64);
impl Lcg {
    pub fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }
    pub fn vec(&mut self) -> Vec3 {
        Vec3::new(self.uniform(), self.uniform(), self.uniform())
    }
}

/// A bar of n lattice sites, spacing h, 19-member groups (radius 1.5 h, as `Material.body_box`),
/// the x < h layer pinned; `jitter` > 0 moves every site by up to jitter·h and shuffles the
/// order (a mesh-sampled stand-in).
pub fn spring_bar(n: [usize; 3], h: f64, jitter: f64) -> BodySpec {
    let mut pos = Vec::new();
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                pos.push(Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h);
            }
        }
    }
    if jitter > 0.0 {
        let mut r = Lcg(3);
        for p in pos.iter_mut() {
            *p += r.vec() * (2.0 * jitter * h);
        }
        for i in (1..pos.len()).rev() {
            let j = ((r.uniform() + 0.5) * (i + 1) as f64) as usize % (i + 1);
            pos.swap(i, j);
        }
    }
    let np = pos.len();
    let radius = if jitter > 0.0 { 1.75 } else { 1.5 };
    let edges = opsim_core::neighbors::radius_edges(&pos, radius * h).unwrap();
    BodySpec {
        masses: vec![1000.0 * h * h * h; np],
        pinned: pos.iter().map(|p| p.x < h).collect(),
        orientations: None,
        radii: vec![Vec3::repeat(0.5 * h); np],
        oriented: false,
        groups: GroupSpec::Implicit(edges),
        mode: Mode::Rigid,
        beta: 0.0,
        alpha: vec![1.0; np],
        plasticity: None,
        stiffness: Some(vec![1e5]),
        positions: pos,
    }
}

/// Closed box mesh [lo, hi] with outward triangles.
pub fn box_mesh(lo: Vec3, hi: Vec3) -> ColliderShape {
    let v: Vec<Vec3> = (0..8)
        .map(|k| {
            Vec3::new(
                if k & 1 == 0 { lo.x } else { hi.x },
                if k & 2 == 0 { lo.y } else { hi.y },
                if k & 4 == 0 { lo.z } else { hi.z },
            )
        })
        .collect();
    let quads = [
        [0, 2, 3, 1], // z = lo
        [4, 5, 7, 6], // z = hi
        [0, 1, 5, 4], // y = lo
        [2, 6, 7, 3], // y = hi
        [0, 4, 6, 2], // x = lo
        [1, 3, 7, 5], // x = hi
    ];
    let mut t = Vec::new();
    for q in quads {
        t.push([q[0], q[1], q[2]]);
        t.push([q[0], q[2], q[3]]);
    }
    ColliderShape::Mesh {
        vertices: v,
        triangles: t,
        solid: true,
    }
}

/// Square of side 2 a in the plane z = 0 as an open mesh (two triangles, normal +z).
pub fn sheet(a: f64) -> ColliderShape {
    ColliderShape::Mesh {
        vertices: vec![
            Vec3::new(-a, -a, 0.0),
            Vec3::new(a, -a, 0.0),
            Vec3::new(a, a, 0.0),
            Vec3::new(-a, a, 0.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        solid: false,
    }
}
