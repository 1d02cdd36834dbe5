//! Stage `dub`: the diffusion of the union of balls and the medial basis (paper §5.2).
//!
//! Each working point's initial ball `(c_i, r_i)` comes from the kernel's per-row sums
//! (eq. 9, accumulated by the kernel stage). DUB diffuses them with `M̂ = D⁻¹M`:
//! `c^t = M̂^t c`, `r^t = M̂^t r` (default t = 4), by `t` products streamed from the chunks.
//!
//! Points without an initial ball (no kept pair with a small enough ball) do not pollute their
//! neighbours: every product is the `M`-weighted mean over the neighbours that *have* a value
//! (a masked diffusion), and a point takes a value once a neighbour does. This is `M̂^t` exactly
//! wherever every point has a ball, which is the paper's setting.
//!
//! The medial basis medializes any per-point function `f` as `M̂^t f`, by the same streamed
//! products (exact), or for large `t` through the eigenpairs:
//! `M̂^t f = D^{-1/2} V Λ^t Vᵀ D^{1/2} f` (eq. 8 with `Ψ = D^{-1/2}V`, `Θ = D^{1/2}V`).

use crate::data::matrix::ChunkedMatrix;
use crate::data::Vec3;
use crate::error::Result;

/// Up to this `t` the medial basis is applied exactly by streamed products; above it through
/// the eigenpairs (each product is a pass over the disk; the eigenpairs make large t free).
pub const EXACT_T_MAX: usize = 64;

/// Apply the masked `M̂` to `values` (`n × width` row-major) `t` times. `known[i]` says
/// whether row i holds a value; rows gain one when a neighbour has one.
///
/// # Errors
/// Chunk read errors.
pub fn diffuse(
    matrix: &ChunkedMatrix,
    values: &mut [f64],
    known: &mut [bool],
    width: usize,
    t: usize,
) -> Result<()> {
    let n = matrix.n() as usize;
    assert_eq!(values.len(), n * width);
    assert_eq!(known.len(), n);
    let mut next = vec![0.0; n * width];
    let mut next_known = vec![false; n];
    for _ in 0..t {
        for blk in matrix.prefetch_blocks(2) {
            let blk = blk?;
            for r in 0..blk.rows() {
                let i = blk.row_start as usize + r;
                let (cols, vals) = blk.row(r);
                let mut w = 0.0;
                let out = &mut next[i * width..(i + 1) * width];
                out.iter_mut().for_each(|v| *v = 0.0);
                for (&j, &m) in cols.iter().zip(vals) {
                    let j = j as usize;
                    if known[j] {
                        let m = m as f64;
                        w += m;
                        for k in 0..width {
                            out[k] += m * values[j * width + k];
                        }
                    }
                }
                if w > 0.0 {
                    out.iter_mut().for_each(|v| *v /= w);
                    next_known[i] = true;
                } else {
                    out.copy_from_slice(&values[i * width..(i + 1) * width]);
                    next_known[i] = known[i];
                }
            }
        }
        values.copy_from_slice(&next);
        known.copy_from_slice(&next_known);
    }
    Ok(())
}

/// Diffused balls: `(centre, radius)` per working point, `None` where no ball reached it.
///
/// # Errors
/// Chunk read errors.
pub fn diffuse_balls(
    matrix: &ChunkedMatrix,
    initial: &[Option<(Vec3, f64)>],
    t: usize,
) -> Result<Vec<Option<(Vec3, f64)>>> {
    let n = initial.len();
    let mut values = vec![0.0; n * 4];
    let mut known = vec![false; n];
    for (i, b) in initial.iter().enumerate() {
        if let Some((c, r)) = b {
            values[i * 4..i * 4 + 4].copy_from_slice(&[c[0], c[1], c[2], *r]);
            known[i] = true;
        }
    }
    diffuse(matrix, &mut values, &mut known, 4, t)?;
    Ok((0..n)
        .map(|i| {
            known[i].then(|| {
                (
                    [values[i * 4], values[i * 4 + 1], values[i * 4 + 2]],
                    values[i * 4 + 3],
                )
            })
        })
        .collect())
}

/// `M̂^t f` through the eigenpairs (for large t): `D^{-1/2} V Λ^t Vᵀ D^{1/2} f` on the
/// connected rows; isolated rows keep `f`.
pub fn medialize_spectral(
    f: &[f64],
    degree: &[f64],
    connected: &[u32],
    values: &[f64],
    vectors: faer::MatRef<'_, f64>,
    t: f64,
) -> Vec<f64> {
    let k = values.len();
    let mut coeff = vec![0.0; k];
    for (c, &i) in connected.iter().enumerate() {
        let g = degree[i as usize].sqrt() * f[i as usize];
        for (q, co) in coeff.iter_mut().enumerate() {
            *co += vectors[(c, q)] * g;
        }
    }
    for (q, co) in coeff.iter_mut().enumerate() {
        *co *= values[q].abs().powf(t)
            * if values[q] < 0.0 && (t as i64) % 2 == 1 {
                -1.0
            } else {
                1.0
            };
    }
    let mut out = f.to_vec();
    for (c, &i) in connected.iter().enumerate() {
        let s: f64 = (0..k).map(|q| vectors[(c, q)] * coeff[q]).sum();
        out[i as usize] = s / degree[i as usize].sqrt();
    }
    out
}

/// Peak bytes of a stage that streams the kernel over `width` values per working point
/// ([`diffuse`]): the values, their next step and the weights per row, and two decoded chunks
/// in flight (the largest ones), each as file, payload and CSR rows.
///
/// # Errors
/// A chunk whose header cannot be read, naming it.
pub fn streamed_bytes(chunks: &[std::path::PathBuf], n: usize, width: usize) -> Result<u64> {
    let mut largest = 0u64;
    for c in chunks {
        let m = crate::data::chunk::read_chunk_header(c)?;
        let csr = m.nnz * 8 + (m.row_count as u64 + 1) * 8;
        largest = largest.max(m.file_len_bytes + 2 * csr);
    }
    Ok(n as u64 * (3 * 8 * width as u64 + 16) + 2 * largest)
}

/// Peak bytes of the stage: the four columns (centre and radius) streamed over the kernel.
///
/// # Errors
/// As [`streamed_bytes`].
pub fn min_bytes(chunks: &[std::path::PathBuf], n: usize) -> Result<u64> {
    streamed_bytes(chunks, n, 4)
}

/// What the stage reads.
pub struct Inputs<'a> {
    /// The working points (their frame and precision for the file).
    pub working_points: &'a crate::data::PointSet,
    /// The kernel's chunks and initial balls.
    pub kernel: &'a crate::stages::kernel::stage::KernelArtifacts,
    /// The diffusion time (`dub.t`).
    pub t: usize,
}

/// Diffuse the union of balls and write it as `balls.ply` (absolute centres, `radius`).
///
/// # Errors
/// Chunk and I/O errors, naming the file.
pub fn run(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
) -> Result<((), crate::pipeline::StageOutput)> {
    use crate::io::ply::{write_ply, PlyData};
    use crate::stages::files;
    let matrix = crate::stages::kernel::stage::open_matrix(&x.kernel.chunks)?;
    let balls = diffuse_balls(&matrix, &x.kernel.balls, x.t)?;
    let kept: Vec<(Vec3, f64)> = balls.iter().flatten().cloned().collect();
    let origin = x.working_points.origin;
    let centres: Vec<_> = kept
        .iter()
        .map(|(c, _)| crate::data::point_set::add(*c, origin))
        .collect();
    let radii: Vec<f32> = kept.iter().map(|(_, r)| *r as f32).collect();
    let ply = ctx.dir.join("balls.ply");
    let mut data = PlyData::new(&centres);
    data.double = files::needs_double(x.working_points);
    data.scalars
        .push(("radius", crate::data::PerPoint::Each(&radii)));
    data.comments
        .push(format!("medial-stream union of balls, DUB t = {}", x.t));
    write_ply(&ply, &data)?;
    let report = serde_json::json!({"t": x.t, "balls": kept.len()});
    Ok(((), files::outputs(vec![ply], report)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(dir: &std::path::Path, dense: &[Vec<f32>]) -> ChunkedMatrix {
        crate::data::matrix::from_dense_for_tests(dir, dense, 2)
    }

    fn dense() -> Vec<Vec<f32>> {
        vec![
            vec![0.0, 1.0, 0.5, 0.0, 0.0],
            vec![1.0, 0.0, 0.25, 0.0, 0.0],
            vec![0.5, 0.25, 0.0, 2.0, 0.0],
            vec![0.0, 0.0, 2.0, 0.0, 0.0],
            vec![0.0, 0.0, 0.0, 0.0, 0.0],
        ]
    }

    /// Plain reference: (D⁻¹M)^t f with every value known (isolated row keeps its value).
    fn reference(d: &[Vec<f32>], f: &[f64], t: usize) -> Vec<f64> {
        let mut v = f.to_vec();
        for _ in 0..t {
            v = (0..d.len())
                .map(|i| {
                    let w: f64 = d[i].iter().map(|&x| x as f64).sum();
                    if w == 0.0 {
                        v[i]
                    } else {
                        (0..d.len()).map(|j| d[i][j] as f64 * v[j]).sum::<f64>() / w
                    }
                })
                .collect();
        }
        v
    }

    #[test]
    fn streamed_diffusion_equals_dense_powers() {
        let dir = tempfile::tempdir().unwrap();
        let d = dense();
        let m = matrix(dir.path(), &d);
        let f = vec![1.0, -2.0, 3.0, 0.5, 7.0];
        for t in [0, 1, 4] {
            let mut v = f.clone();
            let mut known = vec![true; 5];
            diffuse(&m, &mut v, &mut known, 1, t).unwrap();
            let want = reference(&d, &f, t);
            for i in 0..5 {
                assert!(
                    (v[i] - want[i]).abs() < 1e-12,
                    "t={t} row {i}: {} vs {}",
                    v[i],
                    want[i]
                );
            }
        }
    }

    #[test]
    fn points_without_a_ball_take_their_neighbours_mean_and_do_not_pollute() {
        let dir = tempfile::tempdir().unwrap();
        let m = matrix(dir.path(), &dense());
        let initial = vec![
            Some(([0.0, 0.0, 0.0], 1.0)),
            None,
            Some(([2.0, 0.0, 0.0], 3.0)),
            None,
            None,
        ];
        let out = diffuse_balls(&m, &initial, 1).unwrap();
        // Row 1 sees 0 (w 1) and 2 (w 0.25): mean radius (1 + 0.75)/1.25.
        assert!((out[1].unwrap().1 - 1.4).abs() < 1e-12);
        // Row 0 sees only 2 among the known (1 is unknown): radius 3.
        assert!((out[0].unwrap().1 - 3.0).abs() < 1e-12);
        // Row 4 is isolated and has no ball.
        assert!(out[4].is_none());
    }

    #[test]
    fn spectral_medialization_equals_dense_power_for_a_full_eigenbasis() {
        // A connected 4×4 kernel: with all eigenpairs, the spectral form is exact.
        let d: Vec<Vec<f64>> = vec![
            vec![0.0, 1.0, 0.5, 0.0],
            vec![1.0, 0.0, 0.25, 0.375],
            vec![0.5, 0.25, 0.0, 2.0],
            vec![0.0, 0.375, 2.0, 0.0],
        ];
        let deg: Vec<f64> = d.iter().map(|r| r.iter().sum()).collect();
        let s = faer::Mat::from_fn(4, 4, |i, j| d[i][j] / (deg[i] * deg[j]).sqrt());
        let evd = s.self_adjoint_eigen(faer::Side::Lower).unwrap();
        let values: Vec<f64> = (0..4).map(|k| evd.S().column_vector()[k]).collect();
        let f = vec![1.0, 2.0, -1.0, 0.5];
        let got = medialize_spectral(&f, &deg, &[0, 1, 2, 3], &values, evd.U(), 3.0);
        let d32: Vec<Vec<f32>> = d
            .iter()
            .map(|r| r.iter().map(|&x| x as f32).collect())
            .collect();
        // Reference in f64 from the same matrix (f32 entries are exact here).
        let want = reference(&d32, &f, 3);
        for i in 0..4 {
            assert!(
                (got[i] - want[i]).abs() < 1e-9,
                "{i}: {} vs {}",
                got[i],
                want[i]
            );
        }
    }
}
