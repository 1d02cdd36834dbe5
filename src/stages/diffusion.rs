//! Stage `diffusion`: the diffusion map and diffusion distances (paper §4.3, eqs. 5–6).
//!
//! From the eigenpairs `(λ_k, v_k)` of `S = D^{-1/2} M D^{-1/2}` on the connected working
//! points, the right eigenvectors of `M̂ = D⁻¹M` are `ψ_k = D^{-1/2} v_k`, and the map is
//! `Φ_t(i) = (λ_k^t ψ_k(i))_k`. The diffusion distance is `d_t(i, j) = |Φ_t(i) − Φ_t(j)|`.
//!
//! Isolated working points (an empty kernel row: no medial evidence, paper §6) are not in the
//! eigenproblem; they take the map row of their nearest connected working point. Every input
//! point takes the value of its nearest working point ([`crate::stages::sample::WorkingSet`]).
//!
//! The map is stored as one memory-mappable file: a 64-byte little-endian header followed by
//! the `n × k` row-major `f64` matrix, see [`MAP_MAGIC`].

use std::io::Write;
use std::path::Path;

use crate::data::{Column, PerPoint, Vec3};
use crate::error::{Error, IoContext, Result};
use crate::spatial::KnnIndex;

/// Magic of the diffusion-map file. Layout (little-endian): `MSDM` (4 bytes), format version
/// `u32` (= [`MAP_FORMAT_VERSION`]), rows `u64`, columns `u64`, `t` as `f64`, 32 reserved zero
/// bytes, then `rows × columns` `f64`, row-major. The manifest holds its checksum.
pub const MAP_MAGIC: [u8; 4] = *b"MSDM";
/// Version of the diffusion-map file layout.
pub const MAP_FORMAT_VERSION: u32 = 1;
const MAP_HEADER_BYTES: usize = 64;

/// The diffusion map of the working set: one row per working point (isolated ones filled from
/// their nearest connected neighbour).
#[derive(Debug, Clone, PartialEq)]
pub struct DiffusionMap {
    /// Rows (working points).
    pub rows: usize,
    /// Columns (eigenpairs kept).
    pub cols: usize,
    /// Diffusion time.
    pub t: f64,
    /// Row-major `rows × cols`: built on the heap, mapped from `map.f64` once written or
    /// read back, so that a large map is the page cache's to drop, not the process's heap.
    pub data: Column<f64>,
}

impl DiffusionMap {
    /// Build `Φ_t` from eigenpairs on the connected points.
    ///
    /// `connected[c]` is the working index of eigen-row `c`; `degree[i]` the kernel row sum of
    /// working point `i`; `vectors(c, k)` the `k`-th eigenvector's entry at eigen-row `c`.
    /// Isolated points copy the row of their nearest connected working point (`positions`).
    ///
    /// # Panics
    /// When the shapes disagree or no point is connected.
    pub fn build(
        positions: &[Vec3],
        connected: &[u32],
        degree: &[f64],
        values: &[f64],
        vectors: faer::MatRef<'_, f64>,
        t: f64,
    ) -> DiffusionMap {
        let rows = positions.len();
        let cols = values.len();
        assert_eq!(vectors.nrows(), connected.len());
        assert_eq!(vectors.ncols(), cols);
        assert!(
            !connected.is_empty(),
            "a diffusion map needs a connected point"
        );
        let weights: Vec<f64> = values.iter().map(|&l| signed_pow(l, t)).collect();
        let mut data = vec![0.0; rows * cols];
        let mut has_row = vec![false; rows];
        for (c, &i) in connected.iter().enumerate() {
            let inv_sqrt_d = 1.0 / degree[i as usize].sqrt();
            let row = &mut data[i as usize * cols..(i as usize + 1) * cols];
            for k in 0..cols {
                row[k] = weights[k] * vectors[(c, k)] * inv_sqrt_d;
            }
            has_row[i as usize] = true;
        }
        let isolated: Vec<usize> = (0..rows).filter(|&i| !has_row[i]).collect();
        if !isolated.is_empty() {
            let conn_pos: Vec<Vec3> = connected.iter().map(|&i| positions[i as usize]).collect();
            let index = KnnIndex::build(&conn_pos);
            for i in isolated {
                let (c, _) = index.nearest(positions[i]);
                let src = connected[c as usize] as usize;
                let (a, b) = (i.min(src), i.max(src));
                let (lo, hi) = data.split_at_mut(b * cols);
                let (dst, from) = if i < src {
                    (&mut lo[a * cols..(a + 1) * cols], &hi[..cols])
                } else {
                    (&mut hi[..cols], &lo[a * cols..(a + 1) * cols])
                };
                dst.copy_from_slice(from);
            }
        }
        DiffusionMap {
            rows,
            cols,
            t,
            data: data.into(),
        }
    }

    /// Check that the map can give distances: every entry finite, and not every row the
    /// same. A diffusion time so large that `λ^t` overflows (an eigenvalue a rounding
    /// above one) gives infinities and NaNs; one so large that every `λ_k^t` but the
    /// components' `λ = 1` underflows gives a map in which every distance is 0. Both are
    /// errors naming `diffusion.t`, not outputs.
    ///
    /// # Errors
    /// [`Error::Numerical`] of stage `diffusion`.
    pub fn check(&self) -> Result<()> {
        let t = self.t;
        if let Some(at) = self.data.iter().position(|v| !v.is_finite()) {
            return Err(Error::Numerical {
                stage: "diffusion".into(),
                reason: format!(
                    "the diffusion map is not finite (row {}, column {}: {}): λ^t overflows at \
                     diffusion.t = {t}; lower diffusion.t (the paper uses 160)",
                    at / self.cols.max(1),
                    at % self.cols.max(1),
                    self.data[at]
                ),
            });
        }
        if self.rows > 1 {
            let first = self.row(0);
            let all_same = (1..self.rows).all(|i| self.row(i) == first);
            if all_same {
                return Err(Error::Numerical {
                    stage: "diffusion".into(),
                    reason: format!(
                        "every diffusion distance is 0: at diffusion.t = {t} every λ_k^t \
                         below 1 underflows; lower diffusion.t (the paper uses 160)"
                    ),
                });
            }
        }
        Ok(())
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Diffusion distance from working point `source` to every working point.
    pub fn distances_from(&self, source: usize) -> Vec<f64> {
        let s = self.row(source).to_vec();
        (0..self.rows)
            .map(|i| {
                self.row(i)
                    .iter()
                    .zip(&s)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect()
    }

    /// [`DiffusionMap::distances_from`] as the files store it, `f32`.
    pub fn distances_f32(&self, source: usize) -> Vec<f32> {
        self.distances_from(source)
            .iter()
            .map(|&v| v as f32)
            .collect()
    }

    /// Write the map file atomically (layout in [`MAP_MAGIC`]).
    ///
    /// # Errors
    /// [`Error::Io`].
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::io::atomic::write_atomic(path, |w| {
            let mut header = [0u8; MAP_HEADER_BYTES];
            header[..4].copy_from_slice(&MAP_MAGIC);
            header[4..8].copy_from_slice(&MAP_FORMAT_VERSION.to_le_bytes());
            header[8..16].copy_from_slice(&(self.rows as u64).to_le_bytes());
            header[16..24].copy_from_slice(&(self.cols as u64).to_le_bytes());
            header[24..32].copy_from_slice(&self.t.to_le_bytes());
            w.write_all(&header).at(path)?;
            for v in &self.data {
                w.write_all(&v.to_le_bytes()).at(path)?;
            }
            Ok(())
        })
    }

    /// Read a map file, validating its header and length.
    ///
    /// # Errors
    /// [`Error::Corrupt`] / [`Error::IncompatibleFormat`] naming the file.
    pub fn read(path: &Path) -> Result<DiffusionMap> {
        use std::io::Read;
        let mut file = std::fs::File::open(path).at(path)?;
        let size = file.metadata().at(path)?.len();
        let mut header = [0u8; MAP_HEADER_BYTES];
        if size < MAP_HEADER_BYTES as u64
            || file.read_exact(&mut header).is_err()
            || header[..4] != MAP_MAGIC
        {
            return Err(Error::corrupt(
                path,
                "not a diffusion-map file (bad magic or too short)",
            ));
        }
        let u64_at = |o: usize| u64::from_le_bytes(header[o..o + 8].try_into().unwrap());
        let version = u32::from_le_bytes(header[4..8].try_into().unwrap());
        if version != MAP_FORMAT_VERSION {
            return Err(Error::IncompatibleFormat {
                path: path.to_path_buf(),
                found: version,
                supported: format!("{MAP_FORMAT_VERSION}"),
            });
        }
        let (rows, cols) = (u64_at(8), u64_at(16));
        let t = f64::from_le_bytes(header[24..32].try_into().unwrap());
        let body = size - MAP_HEADER_BYTES as u64;
        let expected = rows.checked_mul(cols).and_then(|e| e.checked_mul(8));
        if expected != Some(body) {
            return Err(Error::corrupt(
                path,
                format!("truncated: header says {rows}×{cols} but the body holds {body} bytes"),
            ));
        }
        let (rows, cols) = (rows as usize, cols as usize);
        let data = Column::map_raw(path, MAP_HEADER_BYTES, rows * cols)?;
        Ok(DiffusionMap {
            rows,
            cols,
            t,
            data,
        })
    }
}

/// `λ^t` keeping the sign for odd integer `t` and treating negative λ with non-integer `t` as
/// `|λ|^t` (the map only ever uses the magnitude of what such modes contribute).
fn signed_pow(l: f64, t: f64) -> f64 {
    if l >= 0.0 {
        l.powf(t)
    } else if t.fract() == 0.0 && (t as i64) % 2 != 0 {
        -(-l).powf(t)
    } else {
        (-l).powf(t)
    }
}

/// What the stage reads.
pub struct Inputs<'a> {
    /// The full cloud with its oriented normals (the distance fields are written on it).
    pub cloud: &'a crate::data::PointSet,
    /// The working set and its carry-back map.
    pub working: &'a crate::stages::sample::WorkingSet,
    /// The working points, in working order.
    pub working_points: &'a crate::data::PointSet,
    /// The eigenpairs.
    pub spectrum: &'a crate::stages::eigen::stage::Spectrum,
    /// The diffusion time (`diffusion.t`).
    pub t: f64,
    /// The distance sources, input-point indices (validated).
    pub sources: &'a [usize],
}

/// Peak bytes of the stage over `rows` working points and `cols` eigenpairs: the map and the
/// eigenvectors it is built from.
pub fn min_bytes(rows: usize, cols: usize) -> u64 {
    2 * (rows * cols * 8) as u64
}

/// The stage's value in a finished run directory.
///
/// # Errors
/// I/O errors and a corrupt map file, naming it.
pub fn load(run: &Path) -> Result<DiffusionMap> {
    DiffusionMap::read(&crate::pipeline::graph::Stage::Diffusion.path(run, "map.f64"))
}

/// Build the map and write `map.f64`, `map.npy`, a PLY and an `.npy` per distance source and
/// the first source's picture into the stage's directory.
///
/// # Errors
/// [`Error::Numerical`] for a map that is not finite; I/O errors naming the file.
pub fn run(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
) -> Result<(DiffusionMap, crate::pipeline::StageOutput)> {
    use crate::stages::files;
    let s = x.spectrum;
    let map = DiffusionMap::build(
        &x.working_points.positions,
        &s.connected,
        &s.degree,
        &s.values,
        s.vectors(),
        x.t,
    );
    map.check()?;
    let f = ctx.dir.join("map.f64");
    map.write(&f)?;
    // What later stages hold is the written file, mapped.
    let map = DiffusionMap::read(&f)?;
    let mapped = ctx.dir.join("map.npy");
    crate::io::npy::write(
        &mapped,
        &[map.rows, map.cols],
        crate::io::npy::Order::C,
        &map.data,
    )?;
    let mut out = vec![f, mapped];
    let assign = &x.working.assign;
    let mut preview = None;
    for &src in x.sources {
        // Per working point; every input point takes its working point's.
        let field = map.distances_f32(assign[src] as usize);
        let full = PerPoint::Carried {
            values: &field,
            assign,
        };
        let ply = ctx.dir.join(format!("distance-{src}.ply"));
        files::write_full_ply(&ply, x.cloud, vec![("scalar_distance", full)], vec![], None)?;
        let npy = ctx.dir.join(format!("distance-{src}.npy"));
        files::write_full_npy(&npy, &field, assign)?;
        out.extend([ply, npy]);
        // The first source's field is the picture's.
        preview.get_or_insert(field);
    }
    if let Some(field) = preview {
        let img = crate::render::points_sheet(
            &x.working_points.positions,
            x.working_points.normals.as_deref(),
            &crate::render::colormap(&field),
            files::PREVIEW_PIXELS,
        );
        let png = ctx.dir.join("preview.png");
        crate::render::write_png(&png, &img)?;
        out.push(png);
    }
    let report =
        serde_json::json!({"rows": map.rows, "cols": map.cols, "t": map.t, "sources": x.sources});
    Ok((map, files::outputs(out, report)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy() -> DiffusionMap {
        // Three connected points (0, 1, 3) and one isolated (2, nearest to 3).
        let positions = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [5.0, 0.0, 0.0],
            [4.0, 0.0, 0.0],
        ];
        let connected = vec![0u32, 1, 3];
        let degree = vec![4.0, 1.0, 0.0, 16.0];
        let values = vec![1.0, 0.5];
        let v = faer::Mat::from_fn(3, 2, |r, c| (r * 2 + c) as f64 + 1.0);
        DiffusionMap::build(&positions, &connected, &degree, &values, v.as_ref(), 2.0)
    }

    #[test]
    fn map_is_lambda_t_times_d_inverse_sqrt_v() {
        let m = toy();
        // point 1: eigen-row 1, degree 1: (1^2·3, 0.25·4)
        assert_eq!(m.row(1), &[3.0, 1.0]);
        // point 0: degree 4 → ×0.5: (1·1·0.5, 0.25·2·0.5)
        assert_eq!(m.row(0), &[0.5, 0.25]);
        // point 3: eigen-row 2, degree 16 → ×0.25: (5·0.25, 0.25·6·0.25)
        assert_eq!(m.row(3), &[1.25, 0.375]);
    }

    #[test]
    fn isolated_point_copies_its_nearest_connected_neighbour() {
        let m = toy();
        assert_eq!(m.row(2), m.row(3));
        let d = m.distances_from(3);
        assert_eq!(d[2], 0.0);
        assert!((d[1] - ((3.0f64 - 1.25).powi(2) + (1.0f64 - 0.375).powi(2)).sqrt()).abs() < 1e-15);
    }

    #[test]
    fn file_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("map.f64");
        let m = toy();
        m.write(&p).unwrap();
        let back = DiffusionMap::read(&p).unwrap();
        assert_eq!(back, m);
        assert!(back.data.is_mapped() && !m.data.is_mapped());
        let mut bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..10]).unwrap();
        let e = DiffusionMap::read(&p).unwrap_err().to_string();
        assert!(e.contains("map.f64") && e.contains("too short"), "{e}");
        bytes.truncate(bytes.len() - 3);
        std::fs::write(&p, &bytes).unwrap();
        let e = DiffusionMap::read(&p).unwrap_err().to_string();
        assert!(e.contains("map.f64") && e.contains("truncated"), "{e}");
    }

    #[test]
    fn negative_eigenvalues_with_even_t_do_not_flip_sign() {
        assert_eq!(signed_pow(-0.5, 2.0), 0.25);
        assert_eq!(signed_pow(-0.5, 3.0), -0.125);
    }
}
