//! The low-dimensional view of a task's embeddings that its graphs are built on.
//!
//! Why a projection: the graphs only *nominate* candidate episodes (their representatives are
//! then found exactly, by the pair engine, on the full vectors), so they need the neighbour
//! order, not the similarity. Generic image embeddings concentrate their variance in a few
//! dozen directions; the centred top-`d` principal components keep the order of Euclidean
//! distances (for unit vectors `‖x − y‖² = 2 − 2 cos`) while every distance the graph
//! evaluates costs `d/D` of the full one — the lever on hnsw_rs's insert rate that the
//! 10^4-episode target needs. A projection only shrinks distances, so a projected distance
//! bounds the true similarity from above: `cos ≤ 1 − ‖P(x − y)‖² / 2`, which is what lets
//! a search stop widening once the frames it reaches cannot reach the keep threshold.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use serde::{Deserialize, Serialize};

use super::exact::EpisodeView;

/// A centred linear projection `y = B (x − μ)` onto `out_dim` orthonormal directions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Projection {
    pub in_dim: usize,
    pub out_dim: usize,
    /// `μ`, length `in_dim` (empty without a projection).
    pub mean: Vec<f32>,
    /// `B`, `out_dim × in_dim` row-major: the leading principal directions (empty without a
    /// projection).
    pub basis: Vec<f32>,
}

impl Projection {
    /// Fits the top `out_dim` principal components of `rows` (`n × dim`, row-major). With
    /// `out_dim` 0 or `≥ dim` (or too few rows to estimate them) there is no projection: the
    /// graphs get the vectors as they are, which loses nothing.
    pub fn fit(rows: &[f32], dim: usize, out_dim: usize) -> Projection {
        let n = rows.len().checked_div(dim).unwrap_or(0);
        let mut mean = vec![0.0f64; dim];
        for row in rows.chunks_exact(dim.max(1)) {
            for (m, &v) in mean.iter_mut().zip(row) {
                *m += f64::from(v);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n.max(1) as f64);
        let mean32: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
        if out_dim == 0 || out_dim >= dim || n < 2 {
            return Projection::identity(dim);
        }
        let x = Mat::<f64>::from_fn(n, dim, |i, j| f64::from(rows[i * dim + j]) - mean[j]);
        let Ok(evd) = super::refine::covariance(&x).self_adjoint_eigen(Side::Lower) else {
            return Projection::identity(dim);
        };
        // Eigenvalues come in non-decreasing order: the last columns are the leading ones.
        let u = evd.U();
        let mut basis = Vec::with_capacity(out_dim * dim);
        for c in (dim - out_dim..dim).rev() {
            basis.extend((0..dim).map(|r| u[(r, c)] as f32));
        }
        Projection {
            in_dim: dim,
            out_dim,
            mean: mean32,
            basis,
        }
    }

    /// No projection: vectors pass through (distances are unchanged, so nothing to centre).
    fn identity(dim: usize) -> Projection {
        Projection {
            in_dim: dim,
            out_dim: dim,
            mean: Vec::new(),
            basis: Vec::new(),
        }
    }

    /// Whether vectors pass through unchanged.
    pub fn is_identity(&self) -> bool {
        self.basis.is_empty()
    }

    /// Projects `rows` (`n × in_dim`) into `out` (`n × out_dim`, row-major).
    pub fn project(&self, rows: &[f32], out: &mut Vec<f32>) {
        if self.is_identity() {
            out.clear();
            out.extend_from_slice(rows);
            return;
        }
        let (d, p) = (self.in_dim, self.out_dim);
        let n = rows.len().checked_div(d).unwrap_or(0);
        let centred: Vec<f32> = rows
            .chunks_exact(d.max(1))
            .flat_map(|r| r.iter().zip(&self.mean).map(|(v, m)| v - m))
            .collect();
        out.clear();
        out.resize(n * p, 0.0);
        if n == 0 || p == 0 {
            return;
        }
        let x = MatRef::from_row_major_slice(&centred, n, d);
        let b = MatRef::from_row_major_slice(&self.basis, p, d);
        // Column-major destination (`out` read as p × n): faer's strided row-major
        // destinations are slow, this one is plain.
        let dst = MatMut::from_column_major_slice_mut(out, p, n);
        matmul(dst, Accum::Replace, b, x.transpose(), 1.0, Par::Seq);
    }
}

/// The top `out_dim` principal directions of an even sample of at most `fit_frames`
/// frames of `views` (see [`Projection::fit`]): the hnsw engine's graphs are built on it,
/// and the bounds that skip products ([`super::bound`]) fit theirs the same way.
pub fn fit_on_sample(views: &[EpisodeView<'_>], fit_frames: usize, out_dim: usize) -> Projection {
    let dim = views.first().map_or(0, |v| v.dim);
    let total: usize = views.iter().map(|v| v.len()).sum();
    let step = total.div_ceil(fit_frames.max(1)).max(1);
    let mut sample = Vec::with_capacity(total.div_ceil(step) * dim);
    let mut i = 0usize;
    for v in views {
        for k in 0..v.len() {
            if i.is_multiple_of(step) {
                v.embeddings
                    .slice(k * dim..(k + 1) * dim)
                    .extend_f32(&mut sample);
            }
            i += 1;
        }
    }
    Projection::fit(&sample, dim, out_dim)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_keeps_a_low_rank_corpus_distances() {
        // Points on a 3-dimensional subspace of R^8: 3 components keep every distance.
        let dirs = [
            [1.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.6, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.6, -0.8],
        ];
        let mut rows = Vec::new();
        for i in 0..40 {
            let c = [
                (i as f32 * 0.37).sin(),
                (i as f32 * 0.11).cos(),
                i as f32 / 40.0,
            ];
            for k in 0..8 {
                rows.push(c.iter().zip(&dirs).map(|(cj, d)| cj * d[k]).sum::<f32>() + 0.5);
            }
        }
        let p = Projection::fit(&rows, 8, 3);
        let mut y = Vec::new();
        p.project(&rows, &mut y);
        let d = |v: &[f32], i: usize, j: usize, w: usize| {
            (0..w)
                .map(|k| (v[i * w + k] - v[j * w + k]).powi(2))
                .sum::<f32>()
        };
        for (i, j) in [(0, 1), (3, 17), (5, 39), (20, 21)] {
            assert!((d(&rows, i, j, 8) - d(&y, i, j, 3)).abs() < 1e-4);
        }
    }

    #[test]
    fn projection_never_lengthens_a_distance() {
        let rows: Vec<f32> = (0..30 * 6)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0)
            .collect();
        let p = Projection::fit(&rows, 6, 2);
        let mut y = Vec::new();
        p.project(&rows, &mut y);
        for i in 0..30 {
            for j in 0..30 {
                let full: f32 = (0..6)
                    .map(|k| (rows[i * 6 + k] - rows[j * 6 + k]).powi(2))
                    .sum();
                let low: f32 = (0..2).map(|k| (y[i * 2 + k] - y[j * 2 + k]).powi(2)).sum();
                assert!(low <= full + 1e-4, "{low} > {full}");
            }
        }
    }
}
