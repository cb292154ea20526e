//! The hybrid row: the hemicube's, with exact factors for the receivers near the shooter.
//!
//! Near a shooter the one-point hemicube fails (the proximity and visibility errors of Baum,
//! Rushmeier & Winget 1989: a receiver touching the shooter's edge gets a quarter of its factor).
//! There each receiver `j` instead gets, through reciprocity (`B_e A_e F_ej = B_e A_j F_je`),
//! `F_Pj = A_j Σ_e B_e F_je / Σ_e B_e A_e`: the patch's power spread over its member elements `e` as
//! their received power is ([`PatchShot::member_radiosity`], B in W/m²), and `F_je` the exact
//! point-to-polygon factor from `j`'s centroid to `e` (Lambert's contour integral) times one
//! shadow ray between the centroids (Wallace, Elmquist & Haines 1989).
//!
//! The `F_je` depend on geometry only, so they are found once per patch (in parallel) and kept, up
//! to [`NEAR_CACHE_ENTRIES`] numbers in all; each shot only weights them by its radiosity.
//! The near field moves light between receivers but not in or out of the row: the total that lands
//! stays what the hemicube saw, so a closed room stays closed and no shot creates energy.

use super::hemicube::HemicubeRows;
use super::{element_factor, is_near, Coverage, PatchShot, Row, RowSource, NEAR_FIELD};
use crate::cancel::{Interrupt, Interrupted};
use crate::mesh::{ElementId, PatchId};
use crate::model::Model;
use glam::DVec3;
use rayon::prelude::*;

/// At most this many numbers (8 bytes each) of near-field factors are kept between shots: 64 MiB.
/// A patch usually shoots several times, and its factors depend on geometry only.
pub const NEAR_CACHE_ENTRIES: usize = 8 << 20;

/// A patch of more elements than this shoots by the hemicube alone. Its near field costs members ×
/// near receivers exact factors, which grows as the square of its element count: such patches are
/// the clusters of input triangles that shoot for a scene of more triangles than the element
/// budget ([`crate::mesh`]), where the elements are the input's own and too many to refine anyway.
/// A refined mesh's patches hold about the `patch_elements` setting, at most
/// [`crate::settings::MAX_PATCH_ELEMENTS`] (more where conformity splits further): the cap leaves
/// them twice that, and a test holds every patch of a refined mesh under it.
pub const NEAR_FIELD_MEMBERS: usize = 2 * crate::settings::MAX_PATCH_ELEMENTS;

/// The near field of one patch: its near receivers `(j, at)` in grid order, and for each receiver
/// with any light (`at != u32::MAX`) the factors `F_je` to the patch's elements at
/// `factors[at..at + members]`.
#[derive(Clone, Default)]
struct NearRows {
    entries: Vec<(u32, u32)>,
    factors: Vec<f64>,
}

impl NearRows {
    /// The numbers it holds, as [`NEAR_CACHE_ENTRIES`] counts them.
    fn size(&self) -> usize {
        self.entries.len() + self.factors.len()
    }
}

/// Per-receiver exact factors that replace the hemicube's entries, by element (`< 0`: none), and
/// the elements that have one, in the order they were found.
pub(super) struct Replacements {
    by_element: Vec<f64>,
    list: Vec<u32>,
}

impl Replacements {
    pub(super) fn new(elements: usize) -> Self {
        Replacements { by_element: vec![-1.0; elements], list: Vec::new() }
    }

    pub(super) fn set(&mut self, j: u32, f: f64) {
        self.by_element[j as usize] = f;
        self.list.push(j);
    }

    /// Puts the replacements into `row` in place of its entries for the same elements (which keep
    /// their order; the replacements follow in the order they were set), and clears them. Returns
    /// the row's new total.
    pub(super) fn merge(&mut self, row: &mut Row) -> f64 {
        let near = &self.by_element;
        row.retain(|&(j, _)| near[j.index()] < 0.0);
        for &j in &self.list {
            let f = std::mem::replace(&mut self.by_element[j as usize], -1.0);
            if f > 0.0 {
                row.push((ElementId(j), f));
            }
        }
        self.list.clear();
        row.iter().map(|e| e.1).sum()
    }
}

/// The hybrid row source (see the module docs).
pub struct HybridRows {
    far: HemicubeRows,
    replacements: Replacements,
    /// Each patch's exact near-field factors, found at its first shot and kept while the cache
    /// holds fewer than [`NEAR_CACHE_ENTRIES`] numbers in all (`cached`).
    cache: Vec<Option<NearRows>>,
    cached: usize,
    max_element_size: f64,
}

impl HybridRows {
    pub fn new(model: &Model, resolution: usize) -> Self {
        let mesh = &model.mesh;
        HybridRows {
            far: HemicubeRows::new(model, resolution),
            replacements: Replacements::new(mesh.elements.len()),
            cache: vec![None; mesh.patches.len()],
            cached: 0,
            max_element_size: mesh.elements.iter().map(|e| e.area.sqrt()).fold(0.0, f64::max),
        }
    }

    /// The exact factors `F_je` from every near receiver `j` of patch `p` to each of its elements
    /// `e`: contour integral from the receiver's centroid (Baum et al. 1989) times one shadow ray
    /// between the centroids (Wallace et al. 1989).
    fn near_rows(&self, model: &Model, p: PatchId, interrupted: Interrupt<'_>) -> Result<NearRows, Interrupted> {
        let (mesh, accel) = (&model.mesh, &model.accel);
        let patch = &mesh.patches[p.index()];
        let size_p = patch.area.sqrt();
        let sources: Vec<(DVec3, DVec3, [DVec3; 3])> = mesh
            .patch_members(p)
            .iter()
            .map(|&e| {
                let el = &mesh.elements[e as usize];
                (el.centroid, el.normal, mesh.polygon(el))
            })
            .collect();
        let radius = NEAR_FIELD * size_p.max(self.max_element_size);
        let candidates = accel.near.query(patch.centroid, radius);
        let per_receiver: Vec<Option<(u32, Option<Vec<f64>>)>> = candidates
            .par_iter()
            .enumerate()
            .map(|(k, &j)| {
                if crate::cancel::due(k, interrupted) {
                    return Err(Interrupted);
                }
                let e = &mesh.elements[j.index()];
                if e.patch == p || accel.is_buried(j) || !is_near(e, patch.centroid, size_p) {
                    return Ok(None);
                }
                let factors: Vec<f64> = sources
                    .iter()
                    .map(|&(c, n, corners)| element_factor(&accel.visibility, e, c, n, &corners))
                    .collect();
                Ok(Some((j.0, factors.iter().any(|&f| f > 0.0).then_some(factors))))
            })
            .collect::<Result<_, Interrupted>>()?;
        let mut rows = NearRows::default();
        for (j, factors) in per_receiver.into_iter().flatten() {
            match factors {
                Some(f) => {
                    rows.entries.push((j, rows.factors.len() as u32));
                    rows.factors.extend(f);
                }
                None => rows.entries.push((j, u32::MAX)),
            }
        }
        Ok(rows)
    }
}

impl RowSource<PatchShot<'_>> for HybridRows {
    fn fill(
        &mut self,
        model: &Model,
        shot: &PatchShot<'_>,
        row: &mut Row,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        let cov = self.far.fill(model, shot, row, interrupted)?;
        let total = shot.member_power;
        if total <= 0.0 {
            return Ok(cov);
        }
        let mesh = &model.mesh;
        let p = shot.patch.index();
        if mesh.patches[p].count as usize > NEAR_FIELD_MEMBERS {
            return Ok(cov);
        }
        // F_Pj = A_j Σ_e (B_e / Σ B A) F_je.
        let rows = match self.cache[p].take() {
            Some(rows) => rows,
            None => match self.near_rows(model, shot.patch, interrupted) {
                Ok(rows) => rows,
                Err(e) => {
                    row.clear();
                    return Err(e);
                }
            },
        };
        let k = shot.member_radiosity.len();
        for &(j, at) in &rows.entries {
            let mut f = 0.0;
            if at != u32::MAX {
                let factors = &rows.factors[at as usize..at as usize + k];
                for (b, fe) in shot.member_radiosity.iter().zip(factors) {
                    f += b * fe;
                }
            }
            self.replacements.set(j, f * mesh.elements[j as usize].area / total);
        }
        let size = rows.size();
        if self.cached + size <= NEAR_CACHE_ENTRIES {
            self.cached += size;
            self.cache[p] = Some(rows);
        }
        let landed = self.replacements.merge(row);
        if landed > 0.0 {
            // What lands stays what the hemicube saw (its pixels tile the hemisphere exactly).
            let scale = cov.elements / landed;
            row.iter_mut().for_each(|e| e.1 *= scale);
        }
        Ok(cov)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formfactor::tests::{floor_by_a_wall, from_centre, wall_error};
    use crate::mesh::MeshSettings;
    use crate::settings::MAX_PATCH_ELEMENTS;

    /// A shot from [`floor_by_a_wall`]'s patch: the hemicube's one point misjudges the wall
    /// elements by the patch's edge (the proximity error), the near field gives them the patch's
    /// factor, and the row's total stays the hemicube's.
    #[test]
    fn near_receivers_get_the_patch_s_factor() {
        let (model, p) = floor_by_a_wall();
        let ones = vec![1.0; model.mesh.patches[p.index()].count as usize];
        let shot = from_centre(&model, p, &ones);
        let (mut far, mut hybrid) = (Vec::new(), Vec::new());
        let never = &crate::cancel::never;
        let far_cov = HemicubeRows::new(&model, 128).fill(&model, &shot, &mut far, never).expect("never");
        let cov = HybridRows::new(&model, 128).fill(&model, &shot, &mut hybrid, never).expect("never");
        assert_eq!(cov, far_cov);
        let total: f64 = hybrid.iter().map(|e| e.1).sum();
        assert!((total - cov.elements).abs() < 1e-12, "{total} vs {cov:?}");
        let (hemicube_error, hybrid_error) = (wall_error(&model, p, &far), wall_error(&model, p, &hybrid));
        // Measured: 27.8 % and 5.2 % (the rest is the far wall's pixel error at R = 128).
        assert!(hemicube_error > 0.2, "the hemicube alone is this far off: {hemicube_error}");
        assert!(hybrid_error < 0.12, "hybrid {hybrid_error} against the hemicube's {hemicube_error}");
    }

    /// A patch of exactly [`NEAR_FIELD_MEMBERS`] elements still gets its near field: a 1 m floor of
    /// 128 input triangles (more than the element budget, so kept and clustered into one patch), a
    /// 0.2 m plate standing on its edge, facing it, and a ceiling 1 m above. The plate's factor is
    /// the patch's, not what the hemicube sees from the floor's middle. The patch's rows are
    /// cached at its first shot, and the next shot, from the cache, gives the same row.
    #[test]
    fn a_patch_at_the_cap_gets_its_near_field_and_caches_it() {
        let mut s = crate::scene::Scene::new();
        let m = crate::formfactor::tests::grey(&mut s);
        let grid = crate::formfactor::tests::grid;
        grid(&mut s, m, glam::Vec3::ZERO, (glam::Vec3::X, 8), (glam::Vec3::Y, 8));
        grid(&mut s, m, glam::Vec3::new(0.0, 0.4, 0.0), (glam::Vec3::Y * 0.2, 1), (glam::Vec3::Z * 0.2, 1));
        grid(&mut s, m, glam::Vec3::Z, (glam::Vec3::Y, 1), (glam::Vec3::X, 1));
        let model = Model::of(&s, &MeshSettings { elements_per_patch: 64, ..MeshSettings::new(64) });
        let mesh = &model.mesh;
        let p = mesh.elements[0].patch;
        assert_eq!(mesh.patches[p.index()].count as usize, NEAR_FIELD_MEMBERS);
        let ones = vec![1.0; NEAR_FIELD_MEMBERS];
        let shot = from_centre(&model, p, &ones);
        let never = &crate::cancel::never;
        let plate =
            |row: &Row| -> f64 { row.iter().filter(|e| mesh.elements[e.0.index()].normal.x > 0.5).map(|e| e.1).sum() };
        let mut far = Vec::new();
        HemicubeRows::new(&model, 128).fill(&model, &shot, &mut far, never).expect("never");
        let mut hybrid = HybridRows::new(&model, 128);
        let mut first = Vec::new();
        hybrid.fill(&model, &shot, &mut first, never).expect("never");
        let rows = hybrid.cache[p.index()].as_ref().map(NearRows::size);
        assert_eq!(rows, Some(hybrid.cached), "cached at the first shot");
        // Its receivers: the plate's and the ceiling's elements, never the patch's own.
        let receivers: Vec<u32> = hybrid.cache[p.index()].iter().flat_map(|r| r.entries.iter().map(|e| e.0)).collect();
        assert!(!receivers.is_empty() && receivers.iter().all(|&j| mesh.elements[j as usize].patch != p));
        let mut again = Vec::new();
        hybrid.fill(&model, &shot, &mut again, never).expect("never");
        assert_eq!(first, again);
        let polygon = [
            DVec3::new(0.0, 0.4, 0.0),
            DVec3::new(0.0, 0.6, 0.0),
            DVec3::new(0.0, 0.6, 0.2),
            DVec3::new(0.0, 0.4, 0.2),
        ];
        let exact = crate::formfactor::tests::patch_factor(mesh, p, &polygon);
        let (hemicube, near) = (plate(&far) / exact - 1.0, plate(&first) / exact - 1.0);
        // Measured: −47 % and +2.7 %.
        assert!(hemicube < -0.3, "the hemicube alone is this far off: {hemicube}");
        assert!(near.abs() < 0.06, "{near} against the hemicube's {hemicube}");
    }

    /// The cap leaves out only the patches of unrefined input: every patch of a refined mesh, at
    /// the most elements per patch the settings allow, gets its near field.
    #[test]
    fn every_patch_of_a_refined_mesh_has_its_near_field() {
        let scene = crate::scene::default_scene();
        for budget in [2_000, 16_000] {
            let settings = MeshSettings { elements_per_patch: MAX_PATCH_ELEMENTS, ..MeshSettings::new(budget) };
            let model = Model::of(&scene, &settings);
            let most = model.mesh.patches.iter().map(|p| p.count as usize).max().unwrap_or(0);
            assert!(most <= NEAR_FIELD_MEMBERS, "budget {budget}: a patch of {most} elements");
        }
    }
}
