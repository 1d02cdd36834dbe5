//! Stage `medialize` (paper §5.2, `docs/method.md` §8): per-point fields through the medial
//! basis, `M̂^t f` on the working set, carried back to every input point. For `t ≤`
//! [`dub::EXACT_T_MAX`] the products are exact and stream the kernel; beyond that they go
//! through the eigenpairs.
//!
//! The fields are the job's `dub.medialize` names: the input's own per-point properties, or
//! `distance_N`, the diffusion distance from source `N` of `diffusion.sources`.

use crate::data::matrix::ChunkedMatrix;
use crate::data::PerPoint;
use crate::error::{Error, Result};
use crate::stages::{diffusion, dub, eigen, ingest, sample};

/// What the stage reads.
pub struct Inputs<'a> {
    /// The fields to medialize (`dub.medialize`).
    pub names: &'a [String],
    /// The diffusion time (`dub.t`).
    pub t: usize,
    /// The ingested cloud (its per-point properties).
    pub ing: &'a ingest::Ingested,
    /// The working set and its carry-back map.
    pub working: &'a sample::WorkingSet,
    /// The kernel, for the exact products.
    pub matrix: &'a ChunkedMatrix,
    /// The eigenpairs, for large `t`.
    pub spectrum: &'a eigen::stage::Spectrum,
    /// The diffusion map, for `distance_N`.
    pub map: &'a diffusion::DiffusionMap,
    /// The job's distance sources (input indices).
    pub sources: &'a [usize],
    /// The full cloud with its oriented normals, which the fields are written on.
    pub cloud: &'a crate::data::PointSet,
}

/// Each field of `input.names`, medialized over the working set, as
/// `(scalar_<name>_medial, one value per working point)`: every input point takes its working
/// point's ([`run`] carries them back as it writes).
///
/// # Errors
/// [`Error::Config`] naming `dub.medialize[k]` when a name is neither an input property nor a
/// distance field of the run; kernel read errors.
pub fn medialize(input: &Inputs<'_>) -> Result<Vec<(String, Vec<f32>)>> {
    let mut fields: Vec<(String, Vec<f32>)> = vec![];
    for (k, name) in input.names.iter().enumerate() {
        let mut f = field(name, input).ok_or_else(|| {
            let mut known: Vec<String> = input.ing.scalars.iter().map(|(n, _)| n.clone()).collect();
            known.extend(input.sources.iter().map(|s| format!("distance_{s}")));
            Error::config(
                format!("dub.medialize[{k}]"),
                format!(
                    "no per-point property `{name}` (the input's properties and the run's \
                     distance fields: {})",
                    if known.is_empty() {
                        "none".to_string()
                    } else {
                        known.join(", ")
                    }
                ),
            )
        })?;
        if input.t <= dub::EXACT_T_MAX {
            let mut known = vec![true; f.len()];
            dub::diffuse(input.matrix, &mut f, &mut known, 1, input.t)?;
        } else {
            let s = input.spectrum;
            f = dub::medialize_spectral(
                &f,
                &s.degree,
                &s.connected,
                &s.values,
                s.vectors(),
                input.t as f64,
            );
        }
        let working = f.iter().map(|&v| v as f32).collect();
        fields.push((format!("scalar_{name}_medial"), working));
    }
    Ok(fields)
}

/// The working-set values of the field `name`: an input property, or `distance_N`.
fn field(name: &str, input: &Inputs<'_>) -> Option<Vec<f64>> {
    let working = input.working;
    if let Some((_, values)) = input.ing.scalars.iter().find(|(n, _)| n == name) {
        return Some(
            working
                .indices
                .iter()
                .map(|&i| values[i as usize] as f64)
                .collect(),
        );
    }
    let source: usize = name.strip_prefix("distance_")?.parse().ok()?;
    input
        .sources
        .contains(&source)
        .then(|| input.map.distances_from(working.assign[source] as usize))
}

/// Peak bytes of the stage: one column streamed over the kernel per field.
///
/// # Errors
/// As [`dub::streamed_bytes`].
pub fn min_bytes(chunks: &[std::path::PathBuf], n: usize, fields: usize) -> Result<u64> {
    Ok(dub::streamed_bytes(chunks, n, 1)? * fields as u64)
}

/// Medialize the fields and write them on the full cloud as `medialized.ply`.
///
/// # Errors
/// As [`medialize`]; I/O errors naming the file.
pub fn run(
    ctx: &crate::pipeline::StageCtx,
    x: &Inputs<'_>,
) -> Result<((), crate::pipeline::StageOutput)> {
    let fields = medialize(x)?;
    let ply = ctx.dir.join("medialized.ply");
    let assign = &x.working.assign;
    let scalars = fields
        .iter()
        .map(|(n, values)| (n.as_str(), PerPoint::Carried { values, assign }))
        .collect();
    crate::stages::files::write_full_ply(&ply, x.cloud, scalars, vec![], None)?;
    let report = serde_json::json!({"t": x.t, "fields": x.names});
    Ok(((), crate::stages::files::outputs(vec![ply], report)))
}
