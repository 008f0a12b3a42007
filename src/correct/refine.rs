//! Options beyond the paper that change the embeddings before matching: centring and
//! whitening a task's embeddings. (The others — a quantile threshold, a δ window around the
//! best match, similarity weighting — act on matches; see [`super::matches::select_matches`].)
//!
//! Why centring: generic image embeddings share a large common component (the scene, the
//! robot), so every pair of frames is very similar and the threshold stops discriminating.
//! Removing the task mean leaves what differs between frames; whitening also stops a few
//! dominant directions (lighting, operator) from deciding similarity.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par, Side};

use crate::model::Episode;

/// The task's embeddings, centred (and with `whiten`, whitened) and renormalised, one
/// row-major buffer per episode. A row that becomes (numerically) zero stays zero: it then
/// matches nothing.
pub fn transform(episodes: &[&Episode], whiten: bool) -> Vec<Vec<f32>> {
    let Some(dim) = episodes.first().map(|e| e.dim) else {
        return Vec::new();
    };
    let n: usize = episodes.iter().map(|e| e.len()).sum();
    let mut mean = vec![0.0f64; dim];
    for e in episodes {
        for row in e.embeddings.view().f32().chunks_exact(dim) {
            for (m, &v) in mean.iter_mut().zip(row) {
                *m += f64::from(v);
            }
        }
    }
    mean.iter_mut().for_each(|m| *m /= n.max(1) as f64);
    let centred: Vec<Vec<f64>> = episodes
        .iter()
        .map(|e| {
            e.embeddings
                .view()
                .f32()
                .chunks_exact(dim)
                .flat_map(|row| row.iter().zip(&mean).map(|(&v, m)| f64::from(v) - m))
                .collect()
        })
        .collect();
    let out_rows: Vec<Vec<f64>> = if whiten {
        let w = whitening(&centred, dim, n);
        centred
            .iter()
            .map(|rows| {
                rows.chunks_exact(dim)
                    .flat_map(|x| (0..dim).map(|r| (0..dim).map(|c| w[(r, c)] * x[c]).sum::<f64>()))
                    .collect()
            })
            .collect()
    } else {
        centred
    };
    out_rows
        .into_iter()
        .map(|rows| {
            rows.chunks_exact(dim)
                .flat_map(|x| {
                    let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let scale = if norm < crate::model::MIN_NORM {
                        0.0
                    } else {
                        1.0 / norm
                    };
                    x.iter().map(move |v| (v * scale) as f32)
                })
                .collect()
        })
        .collect()
}

/// `XᵀX / n` of already-centred rows `X` (n × dim): the covariance that whitening and the
/// hnsw engine's projection both decompose.
pub(crate) fn covariance(x: &Mat<f64>) -> Mat<f64> {
    let (n, dim) = (x.nrows(), x.ncols());
    let mut cov = Mat::<f64>::zeros(dim, dim);
    matmul(
        &mut cov,
        Accum::Replace,
        x.transpose(),
        x,
        1.0 / n.max(1) as f64,
        Par::Seq,
    );
    cov
}

/// `W = U · diag(1/√(λ + ε)) · Uᵀ` from the covariance of the centred rows. ε is a small
/// share of the mean eigenvalue, so directions with no variance are not blown up.
fn whitening(centred: &[Vec<f64>], dim: usize, n: usize) -> Mat<f64> {
    let x = Mat::<f64>::from_fn(n, dim, {
        let rows: Vec<&[f64]> = centred.iter().flat_map(|r| r.chunks_exact(dim)).collect();
        move |i, j| rows[i][j]
    });
    let Ok(evd) = covariance(&x).self_adjoint_eigen(Side::Lower) else {
        return Mat::<f64>::identity(dim, dim);
    };
    let (u, s) = (evd.U(), evd.S());
    let mean_ev = (0..dim).map(|i| s[i].max(0.0)).sum::<f64>() / dim as f64;
    let eps = 1e-6 * mean_ev.max(f64::MIN_POSITIVE);
    let scaled = Mat::<f64>::from_fn(dim, dim, |i, j| u[(i, j)] / (s[j].max(0.0) + eps).sqrt());
    let mut w = Mat::<f64>::zeros(dim, dim);
    matmul(
        &mut w,
        Accum::Replace,
        &scaled,
        u.transpose(),
        1.0,
        Par::Seq,
    );
    w
}
