//! A geometric nested-dissection ordering for the sparse Cholesky factors of the physical
//! solver (the scalar system A_L of the direct global step, [`super::direct`], and the 3n
//! Hessian H₀ = a M + K₀ of the quasi-Newton step, [`super::statics`]), and the factor built
//! with it through faer's mid-level symbolic Cholesky.
//!
//! **Why.** On a 3D lattice body the factor's fill is set by the separators an ordering
//! finds: nested dissection [Geo73] orders the two halves of a body before the set of
//! particles that separates them, recursively, so an n³ lattice has a factor of O(n⁴) entries
//! and O(n⁶) work — the optimum for such graphs [LRT79]. faer's default, approximate minimum
//! degree [ADD96], is greedy and local; on these bodies its factor is larger, and the
//! quasi-Newton step's time is the triangular solves with that factor (`docs/theory.md` §6.2).
//! The rest positions give the geometry directly: each level splits a particle set at the
//! median of its longest extent, and the separator is the set of particles on the lower side
//! that couple to the upper side (the matrix graph's own edges, so the two sides are
//! disconnected whatever the groups' reach; a one-sided vertex separator). Sets of at most
//! [`LEAF`] particles, or that do not split, are leaves in their given order. By default both
//! this ordering and AMD are analysed and the one with fewer factor entries is kept
//! ([`FactorOrdering::Smaller`]): on the irregular body of `examples/global_step factor` AMD's
//! is slightly smaller.
//!
//! The ordering is a pure function of the rest positions and the matrix pattern, computed
//! serially, and the numeric work is serial: the factor is the same on any number of threads.
//! [`Factor32`] is the same factor in single precision, for the quasi-Newton step's H₀ (an
//! initial inverse Hessian, not the step's solve: `docs/theory.md` §6.2).
//!
//! * [Geo73] George. Nested dissection of a regular finite element mesh. SIAM J. Numer. Anal.
//!   10(2), 1973.
//! * [LRT79] Lipton, Rose, Tarjan. Generalized nested dissection. SIAM J. Numer. Anal. 16(2),
//!   1979.
//! * [ADD96] Amestoy, Davis, Duff. An approximate minimum degree ordering algorithm. SIAM J.
//!   Matrix Anal. Appl. 17(4), 1996.

use crate::math::{Real, Vec3};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use std::sync::Arc;

/// Largest particle set the dissection leaves unsplit.
const LEAF: usize = 32;

/// Which fill-reducing ordering the sparse factors use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FactorOrdering {
    /// faer's approximate minimum degree.
    Amd,
    /// Geometric nested dissection from the rest positions.
    NestedDissection,
    /// Both analysed, the one with fewer factor entries kept (the default: the dissection
    /// wins on lattice bodies, AMD can on irregular ones; the analyses cost a fraction of the
    /// numeric factorisation).
    Smaller,
}

static ORDERING: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(2);

/// Select the ordering of the sparse factors built from now on, in every world of the process
/// (benchmarks and tests; the default is [`FactorOrdering::Smaller`]).
pub fn set_factor_ordering(o: FactorOrdering) {
    let v = match o {
        FactorOrdering::Amd => 0,
        FactorOrdering::NestedDissection => 1,
        FactorOrdering::Smaller => 2,
    };
    ORDERING.store(v, std::sync::atomic::Ordering::Relaxed);
}

/// The ordering factors are built with now.
pub fn factor_ordering() -> FactorOrdering {
    match ORDERING.load(std::sync::atomic::Ordering::Relaxed) {
        0 => FactorOrdering::Amd,
        1 => FactorOrdering::NestedDissection,
        _ => FactorOrdering::Smaller,
    }
}

static SINGLE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Factor the quasi-Newton step's H₀ in single precision (the default) or double, for systems
/// factored from now on in every world of the process (benchmarks and tests).
pub fn set_single_precision_hessian(on: bool) {
    SINGLE.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Whether the quasi-Newton step's H₀ is factored in single precision.
pub fn single_precision_hessian() -> bool {
    SINGLE.load(std::sync::atomic::Ordering::Relaxed)
}

/// Nested-dissection order of the vertices of a graph with positions `pos` and symmetric
/// adjacency `adj` (self loops allowed): `order[new] = old`.
pub(crate) fn nested_dissection(pos: &[Vec3], adj: &[Vec<u32>]) -> Vec<u32> {
    let n = pos.len();
    let mut order = Vec::with_capacity(n);
    // side[v]: the current split's marker (0 lower, 1 upper); `stamp` says which split set it.
    let mut mark = vec![(0u32, 0u8); n];
    let mut stamp = 0u32;
    let all: Vec<u32> = (0..n as u32).collect();
    dissect(pos, adj, all, &mut order, &mut mark, &mut stamp);
    debug_assert_eq!(order.len(), n);
    order
}

fn dissect(
    pos: &[Vec3],
    adj: &[Vec<u32>],
    set: Vec<u32>,
    order: &mut Vec<u32>,
    mark: &mut [(u32, u8)],
    stamp: &mut u32,
) {
    if set.len() <= LEAF {
        order.extend(set);
        return;
    }
    let (mut lo, mut hi) = (Vec3::repeat(Real::INFINITY), Vec3::repeat(-Real::INFINITY));
    for &v in &set {
        lo = lo.inf(&pos[v as usize]);
        hi = hi.sup(&pos[v as usize]);
    }
    let axis = (hi - lo).imax();
    let mut sorted = set;
    sorted.sort_by(|&u, &v| {
        pos[u as usize][axis]
            .total_cmp(&pos[v as usize][axis])
            .then(u.cmp(&v))
    });
    // Split at the median coordinate, keeping equal coordinates on one side (a lattice plane
    // is not cut).
    let mid = sorted.len() / 2;
    let c = pos[sorted[mid] as usize][axis];
    let cut = sorted.partition_point(|&v| pos[v as usize][axis] < c);
    let cut = if cut == 0 {
        sorted.partition_point(|&v| pos[v as usize][axis] <= c)
    } else {
        cut
    };
    if cut == 0 || cut == sorted.len() {
        order.extend(sorted);
        return;
    }
    *stamp += 1;
    let s = *stamp;
    for (r, &v) in sorted.iter().enumerate() {
        mark[v as usize] = (s, u8::from(r >= cut));
    }
    let upper = sorted.split_off(cut);
    let (mut lower, mut sep) = (Vec::with_capacity(sorted.len()), Vec::new());
    for v in sorted {
        let couples = adj[v as usize].iter().any(|&w| mark[w as usize] == (s, 1));
        if couples {
            sep.push(v);
        } else {
            lower.push(v);
        }
    }
    dissect(pos, adj, lower, order, mark, stamp);
    dissect(pos, adj, upper, order, mark, stamp);
    order.extend(sep);
}

/// A sparse Cholesky factor L Lᵀ = P A Pᵀ by faer's supernodal (or simplicial) kernels with a
/// given or AMD ordering; numeric work serial (the same factor for any thread count).
#[derive(Clone)]
pub(crate) struct Factor {
    sym: Arc<SymbolicCholesky<usize>>,
    vals: Vec<Real>,
}

impl Factor {
    /// Symbolic analysis of the lower triangle (compressed columns) with the ordering
    /// `perm` (`perm[new] = old`; None: AMD).
    pub(crate) fn analyse(
        n: usize,
        col_ptr: &[usize],
        row_idx: &[usize],
        perm: Option<&[usize]>,
    ) -> std::result::Result<Arc<SymbolicCholesky<usize>>, String> {
        let a = SymbolicSparseColMatRef::new_checked(n, n, col_ptr, None, row_idx);
        let inv: Vec<usize>;
        let ord = match perm {
            Some(fwd) => {
                let mut iv = vec![0usize; n];
                for (new, &old) in fwd.iter().enumerate() {
                    iv[old] = new;
                }
                inv = iv;
                SymmetricOrdering::Custom(faer::perm::PermRef::new_checked(fwd, &inv, n))
            }
            None => SymmetricOrdering::Amd,
        };
        factorize_symbolic_cholesky(a, faer::Side::Lower, ord, Default::default())
            .map(Arc::new)
            .map_err(|e| format!("{e:?}"))
    }

    /// Numeric factor of the matrix with the pattern of `sym` and values `vals`.
    pub(crate) fn numeric(
        sym: Arc<SymbolicCholesky<usize>>,
        col_ptr: &[usize],
        row_idx: &[usize],
        vals: &[Real],
    ) -> std::result::Result<Factor, String> {
        let l = llt_values(&sym, col_ptr, row_idx, vals)?;
        Ok(Factor { sym, vals: l })
    }

    /// The symbolic analysis.
    pub(crate) fn sym(&self) -> Arc<SymbolicCholesky<usize>> {
        self.sym.clone()
    }

    /// Entries of the factor L.
    pub(crate) fn nnz(&self) -> usize {
        self.vals.len()
    }

    /// The same matrix factored in single precision (half the bytes a solve reads).
    pub(crate) fn factor_f32(
        sym: Arc<SymbolicCholesky<usize>>,
        col_ptr: &[usize],
        row_idx: &[usize],
        vals: &[Real],
    ) -> std::result::Result<Factor32, String> {
        let v32: Vec<f32> = vals.iter().map(|&v| v as f32).collect();
        let l = llt_values(&sym, col_ptr, row_idx, &v32)?;
        Ok(Factor32 { sym, vals: l })
    }

    /// rhs ← A⁻¹ rhs (any number of columns), serially.
    pub(crate) fn solve_in_place(&self, rhs: faer::MatMut<'_, Real>) {
        let par = faer::Par::Seq;
        let mut mem = MemBuffer::new(self.sym.solve_in_place_scratch::<Real>(rhs.ncols(), par));
        LltRef::new(&self.sym, &self.vals).solve_in_place_with_conj(
            faer::Conj::No,
            rhs,
            par,
            MemStack::new(&mut mem),
        );
    }
}

/// Symbolic analysis for a scalar matrix over particles (`pos[r]` the rest position of row r)
/// with the current ordering; `dofs` coordinates per particle, numbered `dofs·r + d`.
pub(crate) fn analyse_particles(
    pos: &[Vec3],
    dofs: usize,
    col_ptr: &[usize],
    row_idx: &[usize],
) -> std::result::Result<Arc<SymbolicCholesky<usize>>, String> {
    let n = col_ptr.len() - 1;
    let nd = || {
        let np = pos.len();
        let mut adj: Vec<Vec<u32>> = vec![Vec::new(); np];
        for c in 0..n {
            for &r in &row_idx[col_ptr[c]..col_ptr[c + 1]] {
                let (pc, pr) = ((c / dofs) as u32, (r / dofs) as u32);
                if pc != pr {
                    adj[pc as usize].push(pr);
                    adj[pr as usize].push(pc);
                }
            }
        }
        for a in adj.iter_mut() {
            a.sort_unstable();
            a.dedup();
        }
        let order = nested_dissection(pos, &adj);
        let mut perm = Vec::with_capacity(n);
        for &p in &order {
            for d in 0..dofs {
                perm.push(dofs * p as usize + d);
            }
        }
        Factor::analyse(n, col_ptr, row_idx, Some(&perm))
    };
    match factor_ordering() {
        FactorOrdering::Amd => Factor::analyse(n, col_ptr, row_idx, None),
        FactorOrdering::NestedDissection => nd(),
        FactorOrdering::Smaller => {
            let (a, b) = (Factor::analyse(n, col_ptr, row_idx, None)?, nd()?);
            Ok(if b.len_val() <= a.len_val() { b } else { a })
        }
    }
}

/// A single-precision factor ([`Factor::factor_f32`]).
#[derive(Clone)]
pub(crate) struct Factor32 {
    sym: Arc<SymbolicCholesky<usize>>,
    vals: Vec<f32>,
}

impl Factor32 {
    /// rhs ← A⁻¹ rhs in single precision, serially.
    pub(crate) fn solve_in_place(&self, rhs: faer::MatMut<'_, f32>) {
        let par = faer::Par::Seq;
        let mut mem = MemBuffer::new(self.sym.solve_in_place_scratch::<f32>(rhs.ncols(), par));
        LltRef::new(&self.sym, &self.vals).solve_in_place_with_conj(
            faer::Conj::No,
            rhs,
            par,
            MemStack::new(&mut mem),
        );
    }
}

/// The values of L in L Lᵀ = A (A's lower triangle in `col_ptr` / `row_idx` / `vals`) on the
/// symbolic analysis `sym`, serially, in the scalar type of `vals`.
fn llt_values<T: faer::traits::ComplexField + Default + Clone>(
    sym: &SymbolicCholesky<usize>,
    col_ptr: &[usize],
    row_idx: &[usize],
    vals: &[T],
) -> std::result::Result<Vec<T>, String> {
    let n = sym.nrows();
    let a = SymbolicSparseColMatRef::new_checked(n, n, col_ptr, None, row_idx);
    let a = SparseColMatRef::new(a, vals);
    let par = faer::Par::Seq;
    let mut l = vec![T::default(); sym.len_val()];
    let mut mem = MemBuffer::new(sym.factorize_numeric_llt_scratch::<T>(par, Default::default()));
    sym.factorize_numeric_llt(
        &mut l,
        a,
        faer::Side::Lower,
        Default::default(),
        par,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .map_err(|e| format!("{e:?}"))?;
    Ok(l)
}
