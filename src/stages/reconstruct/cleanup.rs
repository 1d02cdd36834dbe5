//! Topology clean-up of the union-of-balls isosurface, before refinement.
//!
//! The union of a few thousand diffused balls is a closed surface, but not always one piece:
//! a pocket of space enclosed by balls yet outside all of them becomes an inner **cavity** (a
//! closed component facing inward, so of negative signed volume), and a stray ball or two
//! that drifted away becomes a small **piece** of its own. Neither is in the scanned object.
//! [`drop_small_components`] keeps the components that enclose a positive volume of at least
//! a fraction of the largest one's, and drops the rest: cavities are filled and stray pieces
//! go, while separate objects of real size stay.

use serde::Serialize;

use crate::data::mesh::Mesh;
use crate::data::point_set::{cross, dot, sub};

/// What [`drop_small_components`] removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CleanupReport {
    /// Components of the isosurface.
    pub components_before: usize,
    /// Inner cavities removed (components of negative volume).
    pub cavities_removed: usize,
    /// Pieces removed for their small volume.
    pub pieces_removed: usize,
    /// Faces removed with them.
    pub faces_removed: usize,
}

/// The signed volume of every component of `mesh` (numbered as [`Mesh::components`] numbers
/// them), each summed about the mesh's first vertex: `Σ a·(b×c)/6` over the component's
/// faces, positive for a closed component facing out.
pub fn component_volumes(mesh: &Mesh, face_label: &[u32], count: usize) -> Vec<f64> {
    let mut vol = vec![0.0; count];
    let Some(&o) = mesh.vertices.first() else {
        return vol;
    };
    for (f, &l) in face_label.iter().enumerate() {
        let [a, b, c] = mesh.triangle(f);
        vol[l as usize] += dot(sub(a, o), cross(sub(b, o), sub(c, o))) / 6.0;
    }
    vol
}

/// `mesh` without its inner cavities and without the components whose volume is below
/// `min_fraction` of the largest component's (with `min_fraction = 0`, only cavities go).
/// The vertices that remain keep their order; unused vertices are dropped. A mesh without a
/// component of positive volume is returned as it is.
pub fn drop_small_components(mesh: &Mesh, min_fraction: f64) -> (Mesh, CleanupReport) {
    let comps = mesh.components();
    let vol = component_volumes(mesh, &comps.face_label, comps.count);
    let largest = vol.iter().copied().fold(0.0, f64::max);
    let mut report = CleanupReport {
        components_before: comps.count,
        ..CleanupReport::default()
    };
    if largest <= 0.0 {
        return (mesh.clone(), report);
    }
    let keep: Vec<bool> = vol
        .iter()
        .map(|&v| v > 0.0 && v >= min_fraction * largest)
        .collect();
    for (&v, &k) in vol.iter().zip(&keep) {
        if !k {
            if v < 0.0 {
                report.cavities_removed += 1;
            } else {
                report.pieces_removed += 1;
            }
        }
    }
    if keep.iter().all(|&k| k) {
        return (mesh.clone(), report);
    }
    let mut used = vec![false; mesh.vertices.len()];
    let faces: Vec<[u32; 3]> = mesh
        .faces
        .iter()
        .zip(&comps.face_label)
        .filter(|(_, &l)| keep[l as usize])
        .map(|(t, _)| {
            t.iter().for_each(|&v| used[v as usize] = true);
            *t
        })
        .collect();
    report.faces_removed = mesh.faces.len() - faces.len();
    let mut new_index = vec![u32::MAX; mesh.vertices.len()];
    let mut vertices = Vec::with_capacity(used.iter().filter(|&&u| u).count());
    for (i, &u) in used.iter().enumerate() {
        if u {
            new_index[i] = vertices.len() as u32;
            vertices.push(mesh.vertices[i]);
        }
    }
    let faces = faces
        .into_iter()
        .map(|t| t.map(|v| new_index[v as usize]))
        .collect();
    (Mesh { vertices, faces }, report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::point_set::{norm, Vec3};
    use crate::stages::reconstruct::isosurface;

    fn sphere(c: Vec3, r: f64, h: f64) -> Mesh {
        let lo = c.map(|x| x - r - 2.0 * h);
        let hi = c.map(|x| x + r + 2.0 * h);
        isosurface::extract(&|x: Vec3| norm(sub(x, c)) - r, lo, hi, h, 8).unwrap()
    }

    /// `b` appended to `a`, its faces reversed when `flip` (a cavity faces inward).
    fn join(a: &Mesh, b: &Mesh, flip: bool) -> Mesh {
        let off = a.vertices.len() as u32;
        let mut m = a.clone();
        m.vertices.extend_from_slice(&b.vertices);
        m.faces.extend(b.faces.iter().map(|t| {
            let t = t.map(|v| v + off);
            if flip {
                [t[0], t[2], t[1]]
            } else {
                t
            }
        }));
        m
    }

    #[test]
    fn cavities_and_small_pieces_go_and_the_big_pieces_stay() {
        let big = sphere([0.0; 3], 1.0, 0.1);
        let cavity = sphere([0.1, 0.0, 0.0], 0.4, 0.1);
        let speck = sphere([3.0, 0.0, 0.0], 0.2, 0.05);
        let second = sphere([0.0, 4.0, 0.0], 0.7, 0.1);
        let m = join(
            &join(&join(&big, &cavity, true), &speck, false),
            &second,
            false,
        );
        assert_eq!(m.components().count, 4);
        let vols = {
            let c = m.components();
            component_volumes(&m, &c.face_label, c.count)
        };
        // Against the whole-mesh volume of each piece alone.
        let alone = [
            big.volume(),
            -cavity.volume(),
            speck.volume(),
            second.volume(),
        ];
        for (v, a) in vols.iter().zip(alone) {
            assert!((v - a).abs() < 1e-9 * a.abs(), "{v} vs {a}");
        }
        let (clean, report) = drop_small_components(&m, 0.05);
        assert_eq!(
            report,
            CleanupReport {
                components_before: 4,
                cavities_removed: 1,
                pieces_removed: 1,
                faces_removed: cavity.faces.len() + speck.faces.len(),
            }
        );
        assert_eq!(clean.components().count, 2);
        assert_eq!(clean.faces.len(), big.faces.len() + second.faces.len());
        assert_eq!(
            clean.vertices.len(),
            big.vertices.len() + second.vertices.len()
        );
        assert!(clean.edge_manifold_report().is_closed_oriented_manifold());
        assert!((clean.volume() - big.volume() - second.volume()).abs() < 1e-9);
        // The kept vertices keep their order.
        assert_eq!(clean.vertices[..big.vertices.len()], big.vertices[..]);
        let shifted: Vec<Vec3> = second.vertices.to_vec();
        assert_eq!(clean.vertices[big.vertices.len()..], shifted[..]);
        // Only cavities with a zero fraction; nothing to do on one sphere.
        assert_eq!(drop_small_components(&m, 0.0).1.pieces_removed, 0);
        let (same, r) = drop_small_components(&big, 0.05);
        assert_eq!(same, big);
        assert_eq!(r.faces_removed, 0);
    }
}
