//! Narrow phase and projection of particle–particle contacts (plain kernels on slices).
//!
//! **Distance.** A pair (i, j) along a unit normal n is separated when
//! (x_i − x_j)·n ≥ s_i(n) + s_j(n), s the support distance (the radius of a sphere,
//! √(nᵀ R D² Rᵀ n) of an ellipsoid with rotation R and radii D). The half-spaces
//! {n·y ≤ n·x_i + s_i(n)} and {n·y ≥ n·x_j − s_j(n)} contain the two shapes, so the constraint
//! always separates them: the distance is conservative (it may push apart ellipsoids whose
//! closest points are off the normal and that touch nowhere), exact for spheres.
//!
//! **Normal.** n is the centre line at the start of the step, n₀ = (x_s,i − x_s,j)/|…|, kept for
//! the whole step: the pair is the half-space constraint above, active while the centres are
//! also within s_i + s_j of each other across n₀ ([`pair_correction`]). A normal fixed for the
//! step keeps pushing the right way when a fast particle has gone past its partner's centre
//! within the step, which the current centre line would pull through (a 4×4×4 box dropped
//! from 30 cm on another sank into it with the current line; it rests with n₀). For resting and
//! slow contacts n₀ is the current line.
//!
//! **Friction** (Macklin et al. 2014, §6.1), on the tangential part t of the pair's relative
//! displacement over the step (what the step's earlier passes left): removed if
//! F + |t| ≤ μ_s Λ (static), shortened by at most μ_k Λ − F (kinetic), where Λ is the pair's
//! normal depth accumulated over the step's passes and F the friction they applied: the step's
//! friction is bounded by μ times its whole normal correction, as an impulse by the normal
//! impulse. With the pass's own depth alone, which is tiny after the first pass, resting
//! bodies creep; comparing |t| alone with μ_s Λ would let a sliding contact stick once the
//! first pass has taken most of t. After the velocity update [`velocity_friction`] spends what
//! is left of the budget on the relative tangential velocity.
//!
//! **Weights.** The correction D (ω times the depth along n, minus friction; ω the
//! over-relaxation) acts on x_i − x_j: i moves by + m_j/(m_i + m_j) λ D and j by
//! − m_i/(m_i + m_j) λ D, with one weight λ = 1/max(n_i, n_j) per pair (n the particles'
//! numbers of touching pairs in the pass). m_i Δx_i + m_j Δx_j = 0: contact conserves linear
//! momentum to rounding; Σ_pairs λ ≤ 1 at every particle keeps the averaged (Jacobi) step
//! bounded, as the groups' weights do.

use crate::math::{Mat3, Real, Vec3};
use crate::step::PAR_MIN;
use rayon::prelude::*;

/// The particles' shapes for contact.
pub struct Shapes<'a> {
    /// Spheres, and ellipsoids with three equal radii: the support distance is `radii.x` in
    /// every direction (exactly; √(nᵀ R r² I Rᵀ n) would only round it).
    pub round: &'a [bool],
    /// Ellipsoid radii; `radii.x` is a sphere's radius.
    pub radii: &'a [Vec3],
    /// R D² Rᵀ of the particles that are not round (anything for the others).
    pub sigma: &'a [Mat3],
    /// Largest radius of each particle, an upper bound of its support distance.
    pub bound: &'a [Real],
}

impl Shapes<'_> {
    /// Support distance of particle i along a unit vector n (always inlined: `perf` showed
    /// it called as a function from the pair passes).
    #[inline(always)]
    pub fn support(&self, i: usize, n: &Vec3) -> Real {
        if self.round[i] {
            self.radii[i].x
        } else {
            n.dot(&(self.sigma[i] * n)).max(0.0).sqrt()
        }
    }
}

/// Friction and over-relaxation of the pair corrections.
#[derive(Clone, Copy, Debug)]
pub struct PairParams {
    /// Static coefficient μ_s.
    pub mu_s: Real,
    /// Kinetic coefficient μ_k.
    pub mu_k: Real,
    /// Over-relaxation ω of the normal correction.
    pub omega: Real,
}

/// Unit start-of-step centre line x_s,i − x_s,j of every pair (zero where the centres
/// coincided: [`pair_correction`] then takes the current line). It is fixed for the step, so
/// it is computed once per step (and after a rebuild of the list), not in every pass.
pub fn start_normals(pairs: &[[u32; 2]], xs: &[Vec3], n0: &mut Vec<Vec3>) {
    n0.resize(pairs.len(), Vec3::zeros());
    pairs
        .par_iter()
        .zip(n0.par_iter_mut())
        .with_min_len(PAR_MIN)
        .for_each(|(pr, n)| {
            let d0 = xs[pr[0] as usize] - xs[pr[1] as usize];
            let len0 = d0.norm();
            *n = if len0 > 0.0 { d0 / len0 } else { Vec3::zeros() };
        });
}

/// Correction D of one pair, its normal, and how far the two overlap along their current
/// centre line as a fraction of the contact distance there (0 when they do not), when it
/// touches. `n0` is the pair's start-of-step normal ([`start_normals`]);
/// `acc` holds the pair's normal depth Λ and friction F accumulated over the step's earlier
/// passes, and is updated.
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn pair_correction(
    i: usize,
    j: usize,
    x: &[Vec3],
    xs: &[Vec3],
    n0: &Vec3,
    shapes: &Shapes,
    pp: &PairParams,
    acc: &mut [Real; 2],
) -> Option<(Vec3, Vec3, Real)> {
    let d = x[i] - x[j];
    let n = if *n0 != Vec3::zeros() {
        *n0
    } else {
        let len = d.norm();
        if len == 0.0 {
            return None; // no direction; the shape-matching round separates coincident centres
        }
        d / len
    };
    let along = d.dot(&n);
    let lat2 = (d - along * n).norm_squared();
    // Touching needs d·n and |d − (d·n) n| below s_i + s_j ≤ b_i + b_j: most candidates of
    // the Verlet list end here, before the support distances of oriented particles (the
    // factor leaves room for their rounding).
    let b = (shapes.bound[i] + shapes.bound[j]) * (1.0 + 1e-9);
    if along >= b || lat2 >= b * b {
        return None;
    }
    let reach = shapes.support(i, &n) + shapes.support(j, &n);
    let depth = reach - along;
    if depth <= 0.0 || lat2 >= reach * reach {
        return None;
    }
    let mut corr = (pp.omega * depth) * n;
    acc[0] += depth;
    if pp.mu_s > 0.0 {
        let rel = (x[i] - xs[i]) - (x[j] - xs[j]);
        let t = rel - rel.dot(&n) * n;
        let tl = t.norm();
        if acc[1] + tl <= pp.mu_s * acc[0] {
            corr -= t;
            acc[1] += tl;
        } else if tl > 0.0 {
            let r = (pp.mu_k * acc[0] - acc[1]).clamp(0.0, tl);
            corr -= t * (r / tl);
            acc[1] += r;
        }
    }
    // How deep the pair is along its current centre line, as a fraction of the contact
    // distance there (the final projection's measure: a pair pulled through its partner
    // within the step is deep along n₀ but may be apart).
    let dist2 = along * along + lat2;
    let cur = if shapes.round[i] && shapes.round[j] {
        reach
    } else if dist2 > 0.0 {
        let u = d / dist2.sqrt();
        shapes.support(i, &u) + shapes.support(j, &u)
    } else {
        reach
    };
    let overlap = if dist2 < cur * cur {
        (cur - dist2.sqrt()) / cur
    } else {
        0.0
    };
    Some((corr, n, overlap))
}

/// Corrections of every pair from the same positions (Jacobi): `d[p]` and `active[p]` out,
/// `acc[p]` the step's accumulated depth and friction, `n0[p]` the start-of-step normals;
/// `n[p]` is written only where `n0[p]` is zero (the normal is the current centre line there,
/// `n0[p]` everywhere else: [`pair_correction`]), which spares a store per pair and pass.
/// Returns the largest overlap along the current centre line of a touching pair of different
/// bodies (`body`), as a fraction of its contact distance there (0 when none).
#[allow(clippy::too_many_arguments)]
pub fn all_corrections(
    pairs: &[[u32; 2]],
    x: &[Vec3],
    xs: &[Vec3],
    n0: &[Vec3],
    shapes: &Shapes,
    pp: &PairParams,
    acc: &mut [[Real; 2]],
    d: &mut [Vec3],
    n: &mut [Vec3],
    active: &mut [bool],
    body: &[u32],
) -> Real {
    pairs
        .par_iter()
        .zip(d.par_iter_mut())
        .zip(n.par_iter_mut())
        .zip(active.par_iter_mut())
        .zip(acc.par_iter_mut())
        .enumerate()
        .with_min_len(PAR_MIN)
        .map(|(k, ((((pr, d), n), a), acc))| {
            let (i, j) = (pr[0] as usize, pr[1] as usize);
            match pair_correction(i, j, x, xs, &n0[k], shapes, pp, acc) {
                Some((c, nn, depth)) => {
                    *d = c;
                    if n0[k] == Vec3::zeros() {
                        *n = nn;
                    }
                    *a = true;
                    if body[i] == body[j] {
                        0.0
                    } else {
                        depth
                    }
                }
                None => {
                    *a = false;
                    0.0
                }
            }
        })
        .reduce(|| 0.0, Real::max)
}

/// Velocity-level friction of a pair after the step (as in Müller et al. 2020, "Detailed rigid
/// body simulation with extended position based dynamics"): the change of the relative
/// tangential velocity v_t with what the step's positional friction F left of its Coulomb
/// budget μ Λ (Λ the step's accumulated normal depth): v_t removed if
/// |v_t| h ≤ μ_s Λ − F, else reduced by (μ_k Λ − F)/h. A sliding contact has spent its budget
/// in the positions (exact Coulomb friction there); a sticking one removes what the passes
/// after its last correction let slip.
#[inline]
pub fn velocity_friction(vt: &Vec3, acc: [Real; 2], mu_s: Real, mu_k: Real, h: Real) -> Vec3 {
    let l = vt.norm();
    if l == 0.0 || mu_s <= 0.0 {
        return Vec3::zeros();
    }
    let [lam, f] = acc;
    if l * h <= mu_s * lam - f {
        -vt
    } else {
        let r = ((mu_k * lam - f) / h).clamp(0.0, l);
        -vt * (r / l)
    }
}

/// Incidence of the pairs on the particles: row offsets, then (pair index, other particle)
/// in pair order.
#[derive(Clone, Debug, Default)]
pub struct Incidence {
    /// Row offsets (len = particles + 1).
    pub offsets: Vec<usize>,
    /// Pair index of each incidence.
    pub pair: Vec<u32>,
    /// The other particle of each incidence (the pair's second when it is larger: pairs are
    /// (i, j) with i < j), so that a gather reads no pair.
    pub other: Vec<u32>,
}

impl Incidence {
    /// Build from pairs sorted by (i, j).
    pub fn build(&mut self, n: usize, pairs: &[[u32; 2]]) {
        self.offsets.clear();
        self.offsets.resize(n + 1, 0);
        for p in pairs {
            self.offsets[p[0] as usize + 1] += 1;
            self.offsets[p[1] as usize + 1] += 1;
        }
        for i in 0..n {
            self.offsets[i + 1] += self.offsets[i];
        }
        self.pair.resize(self.offsets[n], 0);
        self.other.resize(self.offsets[n], 0);
        let mut fill = self.offsets[..n].to_vec();
        for (k, p) in pairs.iter().enumerate() {
            for (e, o) in [(p[0], p[1]), (p[1], p[0])] {
                let f = &mut fill[e as usize];
                self.pair[*f] = k as u32;
                self.other[*f] = o;
                *f += 1;
            }
        }
    }
    /// Incidences of particle i.
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.pair[self.offsets[i]..self.offsets[i + 1]]
    }
}

/// Number of active pairs of every particle.
pub fn active_counts(inc: &Incidence, active: &[bool], count: &mut [u32]) {
    count
        .par_iter_mut()
        .enumerate()
        .with_min_len(PAR_MIN)
        .for_each(|(i, c)| {
            *c = inc.of(i).iter().filter(|&&p| active[p as usize]).count() as u32;
        });
}

/// Share of a pair's correction that particle `i` takes, with the sign for x_i − x_j: the
/// first particle takes m_j/(m_i + m_j), the second −m_i/(m_i + m_j); a pinned particle takes
/// none and its partner all.
#[inline]
pub fn share(first: bool, mi: Real, mj: Real, pin_i: bool, pin_j: bool) -> Real {
    let s = if pin_i {
        0.0
    } else if pin_j {
        1.0
    } else {
        mj / (mi + mj)
    };
    if first {
        s
    } else {
        -s
    }
}

/// Move every particle of the touching pairs `live` (indices into `pairs`, ascending) by the
/// weighted sum of their corrections `d`, as [`gather`] would (the same terms added in the same
/// pair order from zero, so the same bits), but in time proportional to the touching pairs
/// rather than to the particles and their incidences. `count` and `sum` are scratch per
/// particle; `count` is left zero at the particles of `live`. Serial: in the settled pile a
/// pass touches ~5,000 pairs, a few µs of work, less than a parallel gather over all 20,000
/// particles' incidences took.
#[allow(clippy::too_many_arguments)]
pub fn apply_live(
    pairs: &[[u32; 2]],
    live: &[u32],
    d: &[Vec3],
    mass: &[Real],
    pinned: &[bool],
    count: &mut [u32],
    sum: &mut [Vec3],
    x: &mut [Vec3],
) {
    for &k in live {
        let [i, j] = pairs[k as usize];
        for e in [i as usize, j as usize] {
            count[e] = 0;
            sum[e] = Vec3::zeros();
        }
    }
    for &k in live {
        let [i, j] = pairs[k as usize];
        count[i as usize] += 1;
        count[j as usize] += 1;
    }
    for &k in live {
        let [i, j] = pairs[k as usize];
        let (i, j) = (i as usize, j as usize);
        let lam = 1.0 / count[i].max(count[j]) as Real;
        let dk = d[k as usize];
        sum[i] += (share(true, mass[i], mass[j], pinned[i], pinned[j]) * lam) * dk;
        sum[j] += (share(false, mass[j], mass[i], pinned[j], pinned[i]) * lam) * dk;
    }
    for &k in live {
        let [i, j] = pairs[k as usize];
        for e in [i as usize, j as usize] {
            // Once per particle: the count marks it done.
            if count[e] > 0 {
                count[e] = 0;
                if !pinned[e] {
                    x[e] += sum[e];
                }
            }
        }
    }
}

/// Sum of the weighted corrections `val` of the active pairs of particle i (pair order):
/// Σ_p share · ω / max(n_i, n_j) · val\[p\]. Pairs are (i, j) with i < j.
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn gather(
    i: usize,
    inc: &Incidence,
    active: &[bool],
    count: &[u32],
    mass: &[Real],
    pinned: &[bool],
    omega: Real,
    val: &[Vec3],
) -> Vec3 {
    let mut acc = Vec3::zeros();
    let (a, b) = (inc.offsets[i], inc.offsets[i + 1]);
    for (&p, &j) in inc.pair[a..b].iter().zip(&inc.other[a..b]) {
        let p = p as usize;
        if !active[p] {
            continue;
        }
        let j = j as usize;
        let first = j > i;
        let (mi, mj) = (mass[i], mass[j]);
        let lam = omega / count[i].max(count[j]) as Real;
        acc += (share(first, mi, mj, pinned[i], pinned[j]) * lam) * val[p];
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `apply_live` moves the particles by exactly what the per-particle `gather` gives
    /// (bit for bit), pinned particles and unequal masses included.
    #[test]
    fn apply_live_is_the_gather_bit_for_bit() {
        let n = 40;
        let r = |k: usize| ((k as Real * 12.9898).sin() * 43758.5453).fract().abs();
        let mut pairs: Vec<[u32; 2]> = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                if r(i * n + j) < 0.2 {
                    pairs.push([i as u32, j as u32]);
                }
            }
        }
        let active: Vec<bool> = (0..pairs.len()).map(|k| r(7 * k + 3) < 0.5).collect();
        let d: Vec<Vec3> = (0..pairs.len())
            .map(|k| Vec3::new(r(3 * k) - 0.5, r(3 * k + 1) - 0.5, r(3 * k + 2) - 0.5))
            .collect();
        let mass: Vec<Real> = (0..n).map(|i| 0.5 + r(1000 + i)).collect();
        let pinned: Vec<bool> = (0..n).map(|i| i % 9 == 4).collect();
        let x0: Vec<Vec3> = (0..n).map(|i| Vec3::new(i as Real, r(i), 0.3)).collect();
        let mut inc = Incidence::default();
        inc.build(n, &pairs);
        let mut count = vec![0; n];
        active_counts(&inc, &active, &mut count);
        let want: Vec<Vec3> = (0..n)
            .map(|i| {
                let mut x = x0[i];
                if count[i] > 0 && !pinned[i] {
                    x += gather(i, &inc, &active, &count, &mass, &pinned, 1.0, &d);
                }
                x
            })
            .collect();
        let live: Vec<u32> = (0..pairs.len() as u32)
            .filter(|&k| active[k as usize])
            .collect();
        assert!(live.len() > 20 && live.len() < pairs.len());
        let (mut x, mut sum, mut c) = (x0.clone(), vec![Vec3::zeros(); n], vec![7; n]);
        apply_live(&pairs, &live, &d, &mass, &pinned, &mut c, &mut sum, &mut x);
        assert_eq!(x, want);
        assert!(x.iter().zip(&x0).filter(|(a, b)| a != b).count() > n / 2);
    }
}
