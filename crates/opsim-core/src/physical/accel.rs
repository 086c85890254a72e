//! Anderson mixing [AA18] of the local–global iterates.
//!
//! * [AA18] Peng, Deng, Zhang, Liu. Anderson acceleration for geometry optimization and physics
//!   simulation. SIGGRAPH 2018.

use crate::math::{Real, Vec3};
use crate::step::det_dot as dot;

/// Anderson mixing (type II) on the particle positions.
pub(crate) struct Anderson {
    depth: usize,
    df: Vec<Vec<Vec3>>,
    dg: Vec<Vec<Vec3>>,
    prev: Option<(Vec<Vec3>, Vec<Vec3>)>,
}

impl Anderson {
    pub(crate) fn new(depth: usize) -> Anderson {
        Anderson {
            depth,
            df: Vec::new(),
            dg: Vec::new(),
            prev: None,
        }
    }

    pub(crate) fn reset(&mut self) {
        self.df.clear();
        self.dg.clear();
        self.prev = None;
    }

    /// Next iterate from x and its plain update g = G(x).
    pub(crate) fn mix(&mut self, x: &[Vec3], g: &[Vec3]) -> Vec<Vec3> {
        let f: Vec<Vec3> = x.iter().zip(g).map(|(a, b)| b - a).collect();
        if let Some((fp, gp)) = self.prev.take() {
            if self.df.len() == self.depth {
                self.df.remove(0);
                self.dg.remove(0);
            }
            self.df
                .push(f.iter().zip(&fp).map(|(a, b)| a - b).collect());
            self.dg
                .push(g.iter().zip(&gp).map(|(a, b)| a - b).collect());
        }
        self.prev = Some((f.clone(), g.to_vec()));
        let m = self.df.len();
        if m == 0 {
            return g.to_vec();
        }
        let mut gram = nalgebra::DMatrix::<Real>::zeros(m, m);
        let mut rhs = nalgebra::DVector::<Real>::zeros(m);
        for a in 0..m {
            for b in a..m {
                let v = dot(&self.df[a], &self.df[b]);
                gram[(a, b)] = v;
                gram[(b, a)] = v;
            }
            rhs[a] = dot(&self.df[a], &f);
        }
        let tr = gram.trace().max(Real::MIN_POSITIVE);
        for a in 0..m {
            gram[(a, a)] += 1e-12 * tr;
        }
        let Some(gamma) = gram.cholesky().map(|c| c.solve(&rhs)) else {
            return g.to_vec();
        };
        let mut out = g.to_vec();
        for (a, dg) in self.dg.iter().enumerate() {
            let ga = gamma[a];
            for (o, d) in out.iter_mut().zip(dg) {
                *o -= ga * d;
            }
        }
        out
    }
}
