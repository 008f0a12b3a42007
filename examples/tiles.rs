use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use std::time::Instant;
fn main() {
    let dim = 768;
    let nb = 300;
    let na = 300;
    let a: Vec<f32> = (0..na * dim)
        .map(|x| ((x * 7) % 13) as f32 * 0.01)
        .collect();
    let b: Vec<f32> = (0..nb * dim)
        .map(|x| ((x * 5) % 11) as f32 * 0.01)
        .collect();
    let mut sims = vec![0f32; na * nb];
    for &(m, n) in &[
        (32usize, 200usize),
        (48, 200),
        (64, 220),
        (96, 275),
        (128, 300),
        (300, 300),
        (48, 300),
        (96, 300),
    ] {
        let lhs = MatRef::from_row_major_slice(&a[..m * dim], m, dim);
        let bt = MatRef::from_column_major_slice(&b, dim, nb);
        let rhs = bt.subcols(0, n);
        let reps = 2000 * 32 * 200 / (m * n);
        let t = Instant::now();
        for _ in 0..reps {
            let dst = MatMut::from_column_major_slice_with_stride_mut(&mut sims[..], m, n, na);
            matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "{m}x{n}x{dim}: {:.1} GFLOP/s",
            2.0 * (m * n * dim) as f64 * reps as f64 / s / 1e9
        );
        // transposed: b rows as lhs
        let lhs2 = MatRef::from_row_major_slice(&b[..n * dim], n, dim);
        let rhs2 = MatRef::from_column_major_slice(&a[..m * dim], dim, m);
        let t = Instant::now();
        for _ in 0..reps {
            let dst = MatMut::from_column_major_slice_with_stride_mut(&mut sims[..], n, m, nb);
            matmul(dst, Accum::Replace, lhs2, rhs2, 1.0f32, Par::Seq);
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "  T {n}x{m}: {:.1} GFLOP/s",
            2.0 * (m * n * dim) as f64 * reps as f64 / s / 1e9
        );
    }
}
