//! The per-group phase of the fast path in SIMD lanes: several groups' moment matrices,
//! rotations ([`crate::polar_simd::warm_rotation`]) and factored goal maps (T, τ) at once.
//!
//! A batch is `S::F64_LANES` consecutive groups (8 on AVX-512, 4 on AVX2, 1 on the portable
//! backend); batches start at fixed multiples of the lane count inside fixed chunks of
//! [`CHUNK`] groups, so which groups share a batch does not depend on the thread count, and
//! lanes never interact, so it does not matter either. Each lane computes what
//! `OpSolver::fast_group_maps_scalar` computes for its group, in the same operation order (see
//! [`crate::polar_simd`] for the rotation); lanes whose rotation leaves the SIMD iteration and
//! linear-mode groups (whose volume normalisation needs a cube root) are finished by the scalar
//! code from the lane's state.
//!
//! A batch sums its groups' moment terms itself (box sums on lattice bodies, else the member
//! loop, [`ROWS`] groups interleaved, each in its stored order: the bits of the scalar kernel's
//! separate pass), and reads the groups' rest constants (rest centre, mass, weight) from
//! [`GroupLanes`], laid out by lane once per structure, instead of gathering them lane by lane
//! every round.

use super::{gather_sums, LatticeBody, NO_LATTICE, ROWS};
use crate::math::{rot, Quat, Vec3};
use crate::polar::{best_rotation, best_rotation_warm};
use crate::polar_simd::{quat_to_mat, warm_rotation, LMat3, LQuat, L, MAX_LANES};
use crate::shape_match::{linear_blend, Mode, RestShape};
use crate::state::{add12, pack, unpack, Packed};
use pulp::{Simd, WithSimd};

/// Groups per parallel work item (a multiple of every backend's lane count).
pub(super) const CHUNK: usize = 64;

/// Which implementation of the per-group phase runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// The widest SIMD backend this CPU has (AVX-512, else AVX2+FMA, else one lane), picked at
    /// run time.
    Simd,
    /// AVX2 (4 lanes) where available, else one lane.
    Avx2,
    /// The lane code with one lane (pulp's scalar backend).
    Portable,
    /// The previous engine, for comparisons: the scalar per-group path (one group at a time
    /// through [`crate::polar::best_rotation_warm`]), box sums for full lattices in lattice
    /// order only, everything compiled for the baseline target.
    Scalar,
}

impl Default for Kernel {
    /// [`Kernel::from_env`].
    fn default() -> Kernel {
        Kernel::from_env()
    }
}

impl Kernel {
    /// `OPSIM_KERNEL` (`simd`, `avx2`, `portable` or `scalar`), else [`Kernel::Simd`].
    pub fn from_env() -> Kernel {
        match std::env::var("OPSIM_KERNEL").as_deref() {
            Ok("scalar") => Kernel::Scalar,
            Ok("portable") => Kernel::Portable,
            Ok("avx2") => Kernel::Avx2,
            _ => Kernel::Simd,
        }
    }

    /// Lanes per batch of this kernel on this CPU.
    pub fn lanes(self) -> usize {
        struct Lanes;
        impl WithSimd for Lanes {
            type Output = usize;
            #[inline(always)]
            fn with_simd<S: Simd>(self, _: S) -> usize {
                S::F64_LANES
            }
        }
        match self {
            Kernel::Scalar => 1,
            k => k.run(Lanes),
        }
    }

    /// Run `op` on this kernel's backend.
    #[inline]
    pub(super) fn run<Op: WithSimd>(self, op: Op) -> Op::Output {
        match self {
            Kernel::Simd => pulp::Arch::new().dispatch(op),
            #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
            Kernel::Avx2 => match pulp::x86::V3::try_new() {
                Some(v3) => Simd::vectorize(v3, op),
                None => Simd::vectorize(pulp::Scalar::new(), op),
            },
            _ => Simd::vectorize(pulp::Scalar::new(), op),
        }
    }
}

/// Rest constants of every group, one array per quantity (structure of arrays), as the batches
/// load them: a batch of lanes from any group k0 is one unaligned vector load from index k0
/// (built once per structure: no per-lane gathers in the rounds; batches may start anywhere, as
/// the fused path's slabs need). Groups that are not fast, and the [`MAX_LANES`] entries of
/// padding past the last group: zero rest centre, unit mass, zero weight.
#[derive(Clone, Debug, Default)]
pub(super) struct GroupLanes {
    /// Rest centre relative to the body's rest origin, per component.
    pub crel: [Vec<f64>; 3],
    /// Total mass.
    pub mass: Vec<f64>,
    /// Jacobi weight w_k.
    pub weight: Vec<f64>,
}

impl GroupLanes {
    /// The constants of the groups of `g`.
    pub fn build(g: &crate::state::Groups) -> GroupLanes {
        let n = g.len() + MAX_LANES;
        let mut out = GroupLanes {
            crel: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
            mass: vec![1.0; n],
            weight: vec![0.0; n],
        };
        for k in 0..g.len() {
            if !g.fast[k] {
                continue;
            }
            for c in 0..3 {
                out.crel[c][k] = g.rest_center_rel[k][c];
            }
            out.mass[k] = g.rest[k].mass;
            out.weight[k] = g.weight[k];
        }
        out
    }
}

/// `S::F64_LANES` values of `a` from index k (`k + MAX_LANES ≤ a.len()`, the padding).
#[inline(always)]
fn load_from<S: Simd>(s: S, a: &[f64], k: usize) -> L<S> {
    let block: &[f64; MAX_LANES] = a[k..k + MAX_LANES].try_into().unwrap();
    L::load(s, block)
}

/// What the per-group phase reads.
pub(super) struct GroupData<'a> {
    /// [`GroupLanes`] of the groups.
    pub lanes: &'a GroupLanes,
    /// Row offsets and members of the groups (the moment sums of groups off the box-sum path
    /// are summed here, batch by batch, instead of in a pass of their own).
    pub offsets: &'a [usize],
    pub members: &'a [u32],
    /// Per-particle moment terms.
    pub pm: &'a [Packed],
    /// Sum [`ROWS`] groups' members together (else one group at a time; the same bits).
    pub rows: bool,
    pub lat_group: &'a [u32],
    pub lattices: &'a [LatticeBody],
    pub origin: &'a [Vec3],
    pub rest: &'a [RestShape],
    pub mode: &'a [Mode],
    pub beta: &'a [f64],
    pub weight: &'a [f64],
    pub fast: &'a [bool],
    pub crel: &'a [Vec3],
    pub body: &'a [u32],
}

impl GroupData<'_> {
    /// Σ P_j and Σ s_j of fast group k, packed: its box sum, or the sum over its members in
    /// their stored order (as `OpSolver::fast_group_sums` sums them for the scalar kernel).
    #[inline(always)]
    fn sums(&self, k: usize) -> Packed {
        if self.lat_group[k] != NO_LATTICE {
            let lb = &self.lattices[self.lat_group[k] as usize];
            lb.box_at(k - lb.group_start)
        } else {
            let mut sum = [0.0; 12];
            for &i in &self.members[self.offsets[k]..self.offsets[k + 1]] {
                add12(&mut sum, &self.pm[i as usize]);
            }
            sum
        }
    }

    /// Group k is summed over its members (fast, off the box-sum path).
    #[inline(always)]
    fn member_loop(&self, k: usize) -> bool {
        self.fast[k] && self.lat_group[k] == NO_LATTICE
    }

    /// The sums of the `out.len()` groups from k0 (fast ones only), [`ROWS`] member loops
    /// interleaved where `rows` is set and all of them take it.
    #[inline(always)]
    fn batch_sums(&self, k0: usize, out: &mut [Packed]) {
        let n = out.len();
        let mut l = 0;
        if self.rows {
            while l + ROWS <= n {
                let mut rows: [&[u32]; ROWS] = [&[]; ROWS];
                let mut all = true;
                for (r, row) in rows.iter_mut().enumerate() {
                    let k = k0 + l + r;
                    all &= self.member_loop(k);
                    *row = &self.members[self.offsets[k]..self.offsets[k + 1]];
                }
                if !all {
                    break;
                }
                // SAFETY: member lists against the per-particle terms (`OpSolver::prepare`).
                out[l..l + ROWS].copy_from_slice(&unsafe { gather_sums(&rows, self.pm) });
                l += ROWS;
            }
        }
        for (j, o) in out.iter_mut().enumerate().skip(l) {
            if self.fast[k0 + j] {
                *o = self.sums(k0 + j);
            }
        }
    }

    /// The scalar path's goal map of group k from its moment matrix and rotation.
    #[inline]
    pub fn map(&self, k: usize, apq: &crate::math::Mat3, q: &Quat, ss: &Vec3) -> Packed {
        let cr = self.crel[k];
        let c = self.origin[self.body[k] as usize] + ss / self.rest[k].mass;
        let r = rot(q);
        let lin = match self.mode[k] {
            Mode::Linear => linear_blend(apq, &self.rest[k].aqq_inv, &r, self.beta[k]),
            _ => r,
        };
        let t = self.weight[k] * lin;
        pack(&t, &(self.weight[k] * c - t * cr))
    }
}

/// One chunk of groups starting at group `k0`: their fast maps and rotations.
pub(super) struct Chunk<'a, 'b> {
    pub data: &'b GroupData<'a>,
    pub k0: usize,
    pub fm: &'b mut [Packed],
    pub rot: &'b mut [Quat],
}

impl WithSimd for Chunk<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let n = S::F64_LANES;
        let len = self.fm.len();
        // Software pipelining: batch b + 1 is gathered (lane by lane, scalar stores) before
        // batch b is computed, so that the vector loads of a batch's lanes find their stores
        // retired (loaded right after them, each vector load waited for eight scalar stores
        // that store forwarding cannot combine).
        let mut bufs = [Gathered::default(); 2];
        let mut cur = 0;
        if len > 0 {
            gather::<S>(self.data, self.k0, n.min(len), self.rot, &mut bufs[0]);
        }
        let mut base = 0;
        while base < len {
            let lanes = n.min(len - base);
            let next = base + lanes;
            if next < len {
                let (lo, hi) = bufs.split_at_mut(1);
                let nb = if cur == 0 { &mut hi[0] } else { &mut lo[0] };
                let nl = n.min(len - next);
                gather::<S>(
                    self.data,
                    self.k0 + next,
                    nl,
                    &self.rot[next..next + nl],
                    nb,
                );
            }
            compute(
                s,
                self.data,
                self.k0 + base,
                &bufs[cur],
                &mut self.fm[base..base + lanes],
                &mut self.rot[base..base + lanes],
            );
            cur ^= 1;
            base = next;
        }
    }
}

/// A batch's moment sums, origins and warm-start rotations, gathered into lanes
/// (inactive lanes: identity moment, identity rotation, zero sums and origin).
#[derive(Clone, Copy)]
struct Gathered {
    sums: [Packed; MAX_LANES],
    sp: [[[f64; MAX_LANES]; 3]; 3],
    ss: [[f64; MAX_LANES]; 3],
    org: [[f64; MAX_LANES]; 3],
    qa: [[f64; MAX_LANES]; 4],
    active: u32,
    linear: u32,
}

impl Default for Gathered {
    fn default() -> Gathered {
        Gathered {
            sums: [[0.0; 12]; MAX_LANES],
            sp: [[[0.0; MAX_LANES]; 3]; 3],
            ss: [[0.0; MAX_LANES]; 3],
            org: [[0.0; MAX_LANES]; 3],
            qa: [[0.0; MAX_LANES]; 4],
            active: 0,
            linear: 0,
        }
    }
}

/// Gather the batch of `lanes` groups from `k0` (rotations `rot`) into `g`, every lane of
/// `S::F64_LANES` written.
#[inline(always)]
fn gather<S: Simd>(d: &GroupData, k0: usize, lanes: usize, rot: &[Quat], g: &mut Gathered) {
    d.batch_sums(k0, &mut g.sums[..lanes]);
    g.active = 0;
    g.linear = 0;
    for l in 0..S::F64_LANES {
        let k = k0 + l;
        if l >= lanes || !d.fast[k] {
            for (i, row) in g.sp.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    v[l] = if i == j { 1.0 } else { 0.0 };
                }
            }
            for i in 0..3 {
                g.ss[i][l] = 0.0;
                g.org[i][l] = 0.0;
            }
            for (c, v) in g.qa.iter_mut().enumerate() {
                v[l] = if c == 3 { 1.0 } else { 0.0 };
            }
            continue;
        }
        g.active |= 1 << l;
        if d.mode[k] == Mode::Linear {
            g.linear |= 1 << l;
        }
        let p = &g.sums[l];
        for (i, row) in g.sp.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                v[l] = p[i + 3 * j];
            }
        }
        let o = d.origin[d.body[k] as usize];
        for i in 0..3 {
            g.ss[i][l] = p[9 + i];
            g.org[i][l] = o[i];
        }
        let qc = rot[l].coords;
        for (c, v) in g.qa.iter_mut().enumerate() {
            v[l] = qc[c];
        }
    }
}

/// One batch of up to `S::F64_LANES` groups starting at group `k0`, gathered in `g`.
#[inline(always)]
fn compute<S: Simd>(
    s: S,
    d: &GroupData,
    k0: usize,
    g: &Gathered,
    fm: &mut [Packed],
    rot: &mut [Quat],
) {
    let lanes = fm.len();
    let (sums, sp, ss, org, qa) = (&g.sums, &g.sp, &g.ss, &g.org, &g.qa);
    let (active, linear) = (g.active, g.linear);
    // No closures below: a closure handed to a generic function (array::map) is compiled
    // without the backend's target features, and every SIMD operation in it becomes a call.
    let block = d.lanes;
    let mut ss_l = [L::splat(s, 0.0); 3];
    let mut cr_l = [L::splat(s, 0.0); 3];
    for i in 0..3 {
        ss_l[i] = L::load(s, &ss[i]);
        cr_l[i] = load_from(s, &block.crel[i], k0);
    }
    // A_pq = Σ P − (Σ s) c̄ᵀ.
    let mut apq: LMat3<S> = [[L::splat(s, 0.0); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            apq[i][j] = L::load(s, &sp[i][j]) - ss_l[i] * cr_l[j];
        }
    }
    let mut q: LQuat<S> = [L::splat(s, 0.0); 4];
    for c in 0..4 {
        q[c] = L::load(s, &qa[c]);
    }
    let exits = warm_rotation(s, &apq, &mut q, active);
    let scalar = exits.unscaled | exits.restart;
    if scalar != 0 {
        finish_scalar(s, &apq, &mut q, rot, exits, lanes);
    }
    // T = w R, τ = w c − T c̄ with c = origin + Σ s / M.
    let r = quat_to_mat(&q);
    let wl = load_from(s, &block.weight, k0);
    let ml = load_from(s, &block.mass, k0);
    let mut ta = [[[0.0; MAX_LANES]; 3]; 3];
    let mut taua = [[0.0; MAX_LANES]; 3];
    for i in 0..3 {
        let t0 = wl * r[i][0];
        let t1 = wl * r[i][1];
        let t2 = wl * r[i][2];
        let c = L::load(s, &org[i]) + ss_l[i] / ml;
        (wl * c - (t0 * cr_l[0] + t1 * cr_l[1] + t2 * cr_l[2])).store(&mut taua[i]);
        t0.store(&mut ta[i][0]);
        t1.store(&mut ta[i][1]);
        t2.store(&mut ta[i][2]);
    }
    let mut qn = [[0.0; MAX_LANES]; 4];
    for c in 0..4 {
        q[c].store(&mut qn[c]);
    }
    // Scatter.
    for l in 0..lanes {
        if active >> l & 1 == 0 {
            continue;
        }
        {
            // In place (a quaternion built on the stack and copied stalls on store forwarding).
            let c = &mut rot[l].as_mut_unchecked().coords;
            for (i, v) in qn.iter().enumerate() {
                c[i] = v[l];
            }
        }
        if linear >> l & 1 != 0 {
            let k = k0 + l;
            let (sp, ss) = unpack(&sums[l]);
            let apq = sp - ss * d.crel[k].transpose();
            fm[l] = d.map(k, &apq, &rot[l], &ss);
            continue;
        }
        // Scalar loads: each is contained in one of the vector stores above and forwards
        // from it, where the gather the compiler would form waits for them to retire.
        let out = &mut fm[l];
        for i in 0..3 {
            for j in 0..3 {
                out[i + 3 * j] = unsafe { std::ptr::read_volatile(&ta[i][j][l]) };
            }
            out[9 + i] = unsafe { std::ptr::read_volatile(&taua[i][l]) };
        }
    }
}

/// The lanes in `exits` through the scalar rotation functions (from the lane's quaternion, or
/// from the group's stored one for an unscaled matrix).
#[cold]
#[inline(never)]
fn finish_scalar<S: Simd>(
    s: S,
    apq: &LMat3<S>,
    q: &mut LQuat<S>,
    rot: &[Quat],
    exits: crate::polar_simd::Exits,
    lanes: usize,
) {
    let mut aa = [[[0.0; MAX_LANES]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            apq[i][j].store(&mut aa[i][j]);
        }
    }
    let mut qn = [[0.0; MAX_LANES]; 4];
    for c in 0..4 {
        q[c].store(&mut qn[c]);
    }
    for l in 0..lanes {
        if (exits.unscaled | exits.restart) >> l & 1 == 0 {
            continue;
        }
        let a = crate::math::Mat3::from_fn(|i, j| aa[i][j][l]);
        let mut ql = lane_quat(&qn, l);
        if exits.unscaled >> l & 1 != 0 {
            ql = rot[l];
            best_rotation_warm(&a, &mut ql);
        } else {
            best_rotation(&a, &mut ql);
        }
        for (c, v) in qn.iter_mut().enumerate() {
            v[l] = ql.coords[c];
        }
    }
    for c in 0..4 {
        q[c] = L::load(s, &qn[c]);
    }
}

#[inline(always)]
fn lane_quat(q: &[[f64; MAX_LANES]; 4], l: usize) -> Quat {
    Quat::new_unchecked(nalgebra::Quaternion::new(
        q[3][l], q[0][l], q[1][l], q[2][l],
    ))
}
