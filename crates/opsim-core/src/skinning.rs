//! Linear blend skinning of a visual mesh over oriented particles [OP11] §3.
//!
//! Oriented Particles carry a rotation, so a surface mesh can follow a coarse particle body
//! smoothly: each vertex v is bound to k ≤ 4 nearby particles j with weights w_j (Σ w_j = 1)
//! and remembers where it sits in each particle's rest frame,
//!
//! ```text
//!     l_j = R̄_jᵀ (v̄ − x̄_j)             (bind, once)
//!     v   = Σ_j w_j (x_j + R_j l_j)      (deform, every frame)
//! ```
//!
//! with x̄_j, R̄_j the particle's rest position and orientation and x_j, R_j the current ones.
//! At rest v = v̄ (to rounding), and a rigid motion x_j = T x̄_j + t, R_j = T R̄_j of all
//! particles moves every vertex by exactly the same motion, v = T v̄ + t, whatever the weights.
//!
//! The weights are the caller's (the Python layer picks the nearest particles and a smooth
//! fall-off); [`Skin::new`] checks and normalises them. [`Skin::deform`] runs over the vertices
//! in parallel (rayon); each vertex is computed alone in a fixed order, so the result is
//! bit-identical whatever the thread count.
//!
//! * [OP11] Müller, Chentanez. Solid simulation with oriented particles. ACM TOG 30(4), 2011.

use crate::error::{Error, Result};
use crate::math::{rot, Mat3, Quat, Real, Vec3};
use rayon::prelude::*;

/// Most particles one vertex follows.
pub const MAX_INFLUENCES: usize = 4;

/// Skinning weights and rest-frame offsets of a mesh bound to a set of particles.
#[derive(Clone, Debug)]
pub struct Skin {
    indices: Vec<[u32; MAX_INFLUENCES]>,
    weights: Vec<[Real; MAX_INFLUENCES]>,
    local: Vec<[Vec3; MAX_INFLUENCES]>,
    num_particles: usize,
}

impl Skin {
    /// Bind `vertices` (rest positions of the mesh, m) to particles with rest positions
    /// `rest_positions` and rest orientations `rest_orientations`.
    ///
    /// `indices[v]` and `weights[v]` name up to four particles per vertex; unused slots carry
    /// weight 0 (their index must still be valid). Weights must be finite and ≥ 0 with a
    /// positive sum; they are divided by their sum.
    pub fn new(
        vertices: &[Vec3],
        rest_positions: &[Vec3],
        rest_orientations: &[Quat],
        indices: &[[u32; MAX_INFLUENCES]],
        weights: &[[Real; MAX_INFLUENCES]],
    ) -> Result<Skin> {
        let n = rest_positions.len();
        if n == 0 {
            return Err(Error::new(
                "rest_positions: a skin needs at least one particle",
            ));
        }
        if rest_orientations.len() != n {
            return Err(Error::new(format!(
                "rest_orientations: expected {n} rows, got {}",
                rest_orientations.len()
            )));
        }
        let nv = vertices.len();
        if indices.len() != nv || weights.len() != nv {
            return Err(Error::new(format!(
                "indices, weights: expected {nv} rows each (one per vertex), got {} and {}",
                indices.len(),
                weights.len()
            )));
        }
        crate::error::check_points("vertices", vertices)?;
        crate::error::check_points("rest_positions", rest_positions)?;
        let mut norm_w = Vec::with_capacity(nv);
        for (v, (idx, w)) in indices.iter().zip(weights).enumerate() {
            if let Some(&j) = idx.iter().find(|&&j| j as usize >= n) {
                return Err(Error::new(format!(
                    "indices: vertex {v} refers to particle {j} outside 0..{n}"
                )));
            }
            if w.iter().any(|x| !x.is_finite() || *x < 0.0) {
                return Err(Error::new(format!(
                    "weights: vertex {v} has {w:?}; weights must be finite and >= 0"
                )));
            }
            let s: Real = w.iter().sum();
            if s <= 0.0 {
                return Err(Error::new(format!(
                    "weights: vertex {v} has all weights zero"
                )));
            }
            norm_w.push(w.map(|x| x / s));
        }
        let local = vertices
            .par_iter()
            .zip(indices.par_iter())
            .map(|(p, idx)| {
                idx.map(|j| {
                    let j = j as usize;
                    rot(&rest_orientations[j]).transpose() * (p - rest_positions[j])
                })
            })
            .collect();
        Ok(Skin {
            indices: indices.to_vec(),
            weights: norm_w,
            local,
            num_particles: n,
        })
    }

    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    /// True when the skin has no vertex.
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// Number of particles the skin was bound to.
    pub fn num_particles(&self) -> usize {
        self.num_particles
    }

    /// Particle indices per vertex.
    pub fn indices(&self) -> &[[u32; MAX_INFLUENCES]] {
        &self.indices
    }

    /// Normalised weights per vertex.
    pub fn weights(&self) -> &[[Real; MAX_INFLUENCES]] {
        &self.weights
    }

    /// Deformed vertices for particles at `positions` with `orientations`, written to `out`.
    pub fn deform_into(
        &self,
        positions: &[Vec3],
        orientations: &[Quat],
        out: &mut [Vec3],
    ) -> Result<()> {
        let n = self.num_particles;
        if positions.len() != n || orientations.len() != n {
            return Err(Error::new(format!(
                "positions, orientations: the skin was bound to {n} particles, got {} and {}",
                positions.len(),
                orientations.len()
            )));
        }
        if out.len() != self.len() {
            return Err(Error::new(format!(
                "out: expected {} vertices, got {}",
                self.len(),
                out.len()
            )));
        }
        let rots: Vec<Mat3> = orientations.par_iter().map(rot).collect();
        out.par_iter_mut()
            .with_min_len(256)
            .enumerate()
            .for_each(|(v, o)| {
                let (idx, w, l) = (&self.indices[v], &self.weights[v], &self.local[v]);
                let mut acc = Vec3::zeros();
                for s in 0..MAX_INFLUENCES {
                    if w[s] != 0.0 {
                        let j = idx[s] as usize;
                        acc += w[s] * (positions[j] + rots[j] * l[s]);
                    }
                }
                *o = acc;
            });
        Ok(())
    }

    /// Deformed vertices (see [`Skin::deform_into`]).
    pub fn deform(&self, positions: &[Vec3], orientations: &[Quat]) -> Result<Vec<Vec3>> {
        let mut out = vec![Vec3::zeros(); self.len()];
        self.deform_into(positions, orientations, &mut out)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_rot(rng: &mut ChaCha8Rng) -> Quat {
        let axis = Vec3::new(rng.gen(), rng.gen(), rng.gen()) - Vec3::repeat(0.5);
        let axis = nalgebra::Unit::new_normalize(axis + Vec3::new(1e-3, 0.0, 0.0));
        Quat::from_axis_angle(&axis, rng.gen_range(-3.0..3.0))
    }

    /// Particles on a small lattice with random rest orientations, vertices bound to 4 random
    /// particles with random weights.
    fn setup(seed: u64, nv: usize) -> (Vec<Vec3>, Vec<Vec3>, Vec<Quat>, Skin) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut xp = Vec::new();
        for i in 0..4 {
            for j in 0..3 {
                for k in 0..2 {
                    xp.push(Vec3::new(i as Real, j as Real, k as Real) * 0.1);
                }
            }
        }
        let q: Vec<Quat> = xp.iter().map(|_| random_rot(&mut rng)).collect();
        let verts: Vec<Vec3> = (0..nv)
            .map(|_| Vec3::new(rng.gen(), rng.gen(), rng.gen()) * 0.4 - Vec3::repeat(0.05))
            .collect();
        let n = xp.len() as u32;
        let idx: Vec<[u32; 4]> = (0..nv)
            .map(|_| [0; 4].map(|_: u32| rng.gen_range(0..n)))
            .collect();
        let w: Vec<[Real; 4]> = (0..nv)
            .map(|v| {
                let mut w = [0.0; 4].map(|_: Real| rng.gen_range(0.0..1.0));
                if v % 3 == 0 {
                    w[3] = 0.0; // some vertices use fewer influences
                }
                w
            })
            .collect();
        let skin = Skin::new(&verts, &xp, &q, &idx, &w).unwrap();
        (verts, xp, q, skin)
    }

    #[test]
    fn undeformed_body_gives_the_input_mesh() {
        let (verts, xp, q, skin) = setup(1, 500);
        let out = skin.deform(&xp, &q).unwrap();
        for (a, b) in out.iter().zip(&verts) {
            assert!((a - b).norm() < 1e-14, "{a} vs {b}");
        }
    }

    #[test]
    fn rigid_motion_is_followed_exactly() {
        let (verts, xp, q, skin) = setup(2, 500);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let t = random_rot(&mut rng);
        let tr = Vec3::new(0.3, -1.2, 2.5);
        let x2: Vec<Vec3> = xp.iter().map(|p| t * p + tr).collect();
        let q2: Vec<Quat> = q.iter().map(|qi| t * qi).collect();
        let out = skin.deform(&x2, &q2).unwrap();
        for (a, b) in out.iter().zip(&verts) {
            assert!((a - (t * b + tr)).norm() < 1e-13);
        }
    }

    #[test]
    fn a_single_influence_follows_its_particle_frame() {
        let xp = vec![Vec3::new(1.0, 0.0, 0.0)];
        let q = vec![Quat::identity()];
        let v = vec![Vec3::new(1.0, 0.5, 0.0)];
        let skin = Skin::new(&v, &xp, &q, &[[0; 4]], &[[1.0, 0.0, 0.0, 0.0]]).unwrap();
        let quarter = Quat::from_axis_angle(&Vec3::z_axis(), std::f64::consts::FRAC_PI_2);
        let out = skin
            .deform(&[Vec3::new(2.0, 0.0, 0.0)], &[quarter])
            .unwrap();
        assert!((out[0] - Vec3::new(1.5, 0.0, 0.0)).norm() < 1e-15);
    }

    #[test]
    fn weights_are_normalised() {
        let xp = vec![Vec3::zeros(), Vec3::x()];
        let q = vec![Quat::identity(); 2];
        let v = vec![Vec3::new(0.25, 0.0, 0.0)];
        let skin = Skin::new(&v, &xp, &q, &[[0, 1, 0, 0]], &[[3.0, 1.0, 0.0, 0.0]]).unwrap();
        assert_eq!(skin.weights()[0], [0.75, 0.25, 0.0, 0.0]);
        let out = skin.deform(&[Vec3::zeros(), Vec3::x() * 2.0], &q).unwrap();
        // 0.75 * (0, 0.25) + 0.25 * (2 - 0.75) = 0.5
        assert!((out[0].x - 0.5).abs() < 1e-15);
    }

    #[test]
    fn bit_identical_whatever_the_thread_count() {
        let (_, xp, q, skin) = setup(3, 5000);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let x2: Vec<Vec3> = xp
            .iter()
            .map(|p| p + Vec3::new(rng.gen(), rng.gen(), rng.gen()) * 0.05)
            .collect();
        let q2: Vec<Quat> = q.iter().map(|qi| random_rot(&mut rng) * qi).collect();
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| skin.deform(&x2, &q2).unwrap())
        };
        let (a, b) = (run(1), run(3));
        assert!(a.iter().zip(&b).all(|(u, v)| u == v));
    }

    #[test]
    fn bad_input_is_refused() {
        let xp = vec![Vec3::zeros()];
        let q = vec![Quat::identity()];
        let v = vec![Vec3::zeros()];
        let e = Skin::new(&v, &xp, &q, &[[1, 0, 0, 0]], &[[1.0, 0.0, 0.0, 0.0]]).unwrap_err();
        assert!(e.0.starts_with("indices:"), "{e}");
        let e = Skin::new(&v, &xp, &q, &[[0; 4]], &[[0.0; 4]]).unwrap_err();
        assert!(e.0.contains("all weights zero"), "{e}");
        let e = Skin::new(&v, &xp, &q, &[[0; 4]], &[[-1.0, 2.0, 0.0, 0.0]]).unwrap_err();
        assert!(e.0.starts_with("weights:"), "{e}");
        let e = Skin::new(&v, &[], &[], &[[0; 4]], &[[1.0, 0.0, 0.0, 0.0]]).unwrap_err();
        assert!(e.0.starts_with("rest_positions:"), "{e}");
        let skin = Skin::new(&v, &xp, &q, &[[0; 4]], &[[1.0, 0.0, 0.0, 0.0]]).unwrap();
        let e = skin
            .deform(&[Vec3::zeros(); 2], &[Quat::identity(); 2])
            .unwrap_err();
        assert!(e.0.contains("bound to 1 particles"), "{e}");
    }
}
