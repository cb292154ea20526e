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
