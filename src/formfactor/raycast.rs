//! Exact rows, no hemicube: every receiver gets a point-to-polygon factor times ray-cast visibility.
//!
//! Receivers near the patch are treated as [`super::hybrid`] treats them (exact factors from the
//! receiver's centroid to each lit member element, through reciprocity); far ones get the factor
//! from the shot's eye point to the receiver's polygon (a fine source this far out) times one shadow
//! ray. What the row leaves over escapes; its total is kept at most 1, so no shot creates energy.
//! Slow (a loop over every element per shot): a reference mode, not a default.

use super::hybrid::Replacements;
use super::{element_factor, is_near, Coverage, PatchShot, Row, RowSource, EYE_LIFT};
use crate::analytic::{clip_to_hemisphere, point_to_polygon};
use crate::cancel::{Interrupt, Interrupted};
use crate::mesh::ElementId;
use crate::model::Model;
use glam::DVec3;

/// The ray-cast row source (see the module docs).
pub struct RaycastRows {
    replacements: Replacements,
}

impl RaycastRows {
    pub fn new(model: &Model) -> Self {
        RaycastRows { replacements: Replacements::new(model.mesh.elements.len()) }
    }

    /// Sets every receiver's exact factor in `self.replacements`.
    fn factors(&mut self, model: &Model, shot: &PatchShot<'_>, interrupted: Interrupt<'_>) -> Result<(), Interrupted> {
        let (mesh, accel) = (&model.mesh, &model.accel);
        let vis = &accel.visibility;
        let patch = &mesh.patches[shot.patch.index()];
        let size_p = patch.area.sqrt();
        let (eye, eye_normal) = (shot.point + shot.normal * (EYE_LIFT * size_p), shot.normal);
        // The shooter's lit elements: centroid, normal, polygon, radiosity.
        let sources: Vec<(DVec3, DVec3, [DVec3; 3], f64)> = mesh
            .patch_members(shot.patch)
            .iter()
            .zip(shot.member_radiosity)
            .filter(|&(_, &b)| b > 0.0)
            .map(|(&e, &b)| {
                let el = &mesh.elements[e as usize];
                (el.centroid, el.normal, mesh.polygon(el), b)
            })
            .collect();
        for (j, e) in mesh.elements.iter().enumerate() {
            if crate::cancel::due(j, interrupted) {
                return Err(Interrupted);
            }
            if e.patch == shot.patch || accel.is_buried(ElementId(j as u32)) {
                continue;
            }
            let f = if is_near(e, patch.centroid, size_p) {
                let f: f64 = sources.iter().map(|&(c, n, corners, b)| b * element_factor(vis, e, c, n, &corners)).sum();
                f * e.area / shot.member_power
            } else {
                let to = e.centroid - eye;
                if eye_normal.dot(to) <= 0.0 || e.normal.dot(to) >= 0.0 {
                    continue;
                }
                let poly = clip_to_hemisphere(eye, eye_normal, &mesh.polygon(e));
                let unoccluded = if poly.len() >= 3 { point_to_polygon(eye, eye_normal, &poly) } else { 0.0 };
                if unoccluded > 0.0 && vis.clear(eye, eye_normal, e.centroid, e.normal) {
                    unoccluded
                } else {
                    0.0
                }
            };
            self.replacements.set(j as u32, f);
        }
        Ok(())
    }
}

impl RowSource<PatchShot<'_>> for RaycastRows {
    fn fill(
        &mut self,
        model: &Model,
        shot: &PatchShot<'_>,
        row: &mut Row,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        row.clear();
        if interrupted() {
            return Err(Interrupted);
        }
        if shot.member_power <= 0.0 {
            // Nothing lit to shoot from: all of it is unaccounted for, so it leaves.
            return Ok(Coverage { elements: 0.0, occluders: 0.0, escaped: 1.0 });
        }
        if let Err(e) = self.factors(model, shot, interrupted) {
            self.replacements.merge(row);
            row.clear();
            return Err(e);
        }
        let landed = self.replacements.merge(row);
        if landed > 1.0 {
            row.iter_mut().for_each(|e| e.1 /= landed);
        }
        let elements = landed.min(1.0);
        Ok(Coverage { elements, occluders: 0.0, escaped: 1.0 - elements })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formfactor::tests::{floor_by_a_wall, from_centre, grey, grid, patch_factor, wall_error};
    use crate::mesh::MeshSettings;
    use crate::scene::Scene;
    use glam::Vec3;

    /// One shot from [`floor_by_a_wall`]'s patch: the ceiling is all far, and gets the factor
    /// from the lifted eye to it (the sum of its elements' polygons); the wall is mostly near, and
    /// gets the patch's factor to it, in all and element by element.
    #[test]
    fn far_receivers_get_the_eye_s_factor_and_near_ones_the_patch_s() {
        let (model, p) = floor_by_a_wall();
        let mesh = &model.mesh;
        let patch = &mesh.patches[p.index()];
        let size_p = patch.area.sqrt();
        let ones = vec![1.0; patch.count as usize];
        let shot = from_centre(&model, p, &ones);
        let mut row = Vec::new();
        let cov = RaycastRows::new(&model).fill(&model, &shot, &mut row, &crate::cancel::never).expect("never");
        let total_on = |facing: DVec3| -> f64 {
            row.iter().filter(|&&(j, _)| mesh.elements[j.index()].normal.dot(facing) > 0.5).map(|e| e.1).sum()
        };
        let (ceiling, wall) = (total_on(DVec3::NEG_Z), total_on(DVec3::X));
        assert!((cov.elements - row.iter().map(|e| e.1).sum::<f64>()).abs() < 1e-12);
        assert!((cov.elements - ceiling - wall).abs() < 1e-12, "nothing lands on the floor");
        let eye = patch.centroid + patch.normal * (EYE_LIFT * size_p);
        let square = |o: DVec3, u: DVec3, v: DVec3| [o, o + u, o + u + v, o + v];
        let from_eye = point_to_polygon(eye, patch.normal, &square(DVec3::Z, DVec3::X, DVec3::Y));
        assert!((ceiling / from_eye - 1.0).abs() < 1e-9, "ceiling {ceiling} against {from_eye}");
        let exact = patch_factor(mesh, p, &square(DVec3::ZERO, DVec3::Y, DVec3::Z));
        // Measured: +0.13 % (each near receiver's factor is taken from its centroid).
        assert!((wall / exact - 1.0).abs() < 3e-3, "wall {wall} against {exact}");
        // Element by element: measured 3.9 % (26 % with the eye's factor for every receiver).
        let each = wall_error(&model, p, &row);
        assert!(each < 0.09, "{each}");
    }

    /// Far receivers that face away from the shooter, or lie behind it, get nothing: a 4 m plate
    /// 3 m above a floor patch facing up (away), and one 3 m below facing up (towards the floor's
    /// back). The row is empty and every bit of the shot escapes.
    #[test]
    fn far_receivers_facing_away_or_behind_get_nothing() {
        let mut s = Scene::new();
        let m = grey(&mut s);
        grid(&mut s, m, Vec3::new(-0.5, -0.5, 0.0), (Vec3::X, 8), (Vec3::Y, 8));
        for z in [3.0, -3.0] {
            grid(&mut s, m, Vec3::new(-2.0, -2.0, z), (Vec3::X * 4.0, 1), (Vec3::Y * 4.0, 1));
        }
        let model = Model::of(&s, &MeshSettings { elements_per_patch: 4, ..MeshSettings::new(64) });
        let p = model.mesh.elements[0].patch;
        let ones = vec![1.0; model.mesh.patches[p.index()].count as usize];
        let shot = from_centre(&model, p, &ones);
        let mut row = Vec::new();
        let cov = RaycastRows::new(&model).fill(&model, &shot, &mut row, &crate::cancel::never).expect("never");
        assert!(row.is_empty() && cov.elements == 0.0 && cov.escaped == 1.0, "{row:?}, {cov:?}");
    }

    /// Two copies of a 4 m ceiling 1 m above a floor patch (a duplicated triangle soup) would each
    /// take most of its shot: the row still hands out no more than the shot, split evenly.
    #[test]
    fn a_row_never_lands_more_than_the_shot() {
        let mut s = Scene::new();
        let m = grey(&mut s);
        grid(&mut s, m, Vec3::new(-0.5, -0.5, 0.0), (Vec3::X, 8), (Vec3::Y, 8));
        for _ in 0..2 {
            grid(&mut s, m, Vec3::new(-2.0, -2.0, 1.0), (Vec3::Y * 4.0, 1), (Vec3::X * 4.0, 1));
        }
        let model = Model::of(&s, &MeshSettings { elements_per_patch: 4, ..MeshSettings::new(64) });
        let mesh = &model.mesh;
        assert_eq!(mesh.elements.len(), 128 + 2 * 2, "the input's own triangles");
        let p = mesh.elements[0].patch;
        let patch = &mesh.patches[p.index()];
        let ones = vec![1.0; patch.count as usize];
        let shot = from_centre(&model, p, &ones);
        let mut row = Vec::new();
        let cov = RaycastRows::new(&model).fill(&model, &shot, &mut row, &crate::cancel::never).expect("never");
        let share = |copy: usize| -> f64 { row.iter().filter(|e| e.0.index() / 2 == 64 + copy).map(|e| e.1).sum() };
        let total: f64 = row.iter().map(|e| e.1).sum();
        assert!((total - 1.0).abs() < 1e-12 && cov.elements == 1.0 && cov.escaped == 0.0, "{total}, {cov:?}");
        assert!((share(0) - 0.5).abs() < 1e-9 && (share(1) - 0.5).abs() < 1e-9, "{} and {}", share(0), share(1));
    }
}
