//! Rows of directional lights (the sun), shot once each, exactly.
//!
//! A sun of irradiance `E⊥` (W/m² on a surface facing it, [`crate::scene::Sun`]) travelling along
//! `d` delivers to element `j` of area `A_j` and unit normal `n_j` the power
//!
//! `Φ_j = E⊥ max(0, −n_j·d) V_j A_j`,
//!
//! with `V_j` the fraction of the element in light: of [`SUN_SAMPLES`] points spread evenly over
//! it, those whose shadow ray towards the sun leaves the scene. Its power is what it delivers,
//! `Φ = Σ_j Φ_j` (light passing the scene by is no part of it), so its row `F_j = Φ_j / Φ` lands
//! whole. A plate turned θ away from the sun receives `E⊥ cos θ` exactly: parallel light has no
//! proximity or aliasing error, only the quantised visible fraction of the elements a shadow's edge
//! crosses.
//!
//! Shadow rays, not an orthographic item buffer over the scene's bounds: the rays see each element
//! at its own sample points whatever its size, where a buffer's pixels would have to be smaller
//! than the smallest element's footprint; their cost (`SUN_SAMPLES` rays per lit element, in
//! parallel) is a small part of a solve (README, "Sun and sky").

use super::{spread_points, Coverage, Row, RowSource, SunShot};
use crate::cancel::{Interrupt, Interrupted};
use crate::color::Power;
use crate::mesh::ElementId;
use crate::model::Model;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// Points per element the visible fraction is sampled at, as strips along each edge (`n²`
/// points): 16, so a shadow's edge is placed to a sixteenth of the area of each element it crosses.
pub const SUN_STRIPS: usize = 4;
pub const SUN_SAMPLES: usize = SUN_STRIPS * SUN_STRIPS;

/// The sun row source; keeps the power its last row delivers.
#[derive(Default)]
pub struct SunRows {
    delivered: Power,
}

impl SunRows {
    /// The power the last filled row hands out, W: what the sun delivers to the scene.
    pub fn delivered(&self) -> Power {
        self.delivered
    }
}

/// `max(0, −n·d) V A` of every element (m², the area it presents to the light, in light), or
/// `Err` when interrupted. Buried elements receive nothing.
pub(crate) fn lit_areas(model: &Model, sun: usize, interrupted: Interrupt<'_>) -> Result<Vec<f64>, Interrupted> {
    let (mesh, accel) = (&model.mesh, &model.accel);
    let to_sun = -model.lights.suns[sun].direction;
    let stop = AtomicBool::new(false);
    let lit = mesh
        .elements
        .par_iter()
        .enumerate()
        .map(|(j, e)| {
            if crate::cancel::due(j, interrupted) {
                stop.store(true, Ordering::Relaxed);
            }
            let cos = e.normal.dot(to_sun);
            if cos <= 0.0 || accel.is_buried(ElementId(j as u32)) || stop.load(Ordering::Relaxed) {
                return 0.0;
            }
            let p = mesh.polygon(e);
            let seen = spread_points(&p, SUN_STRIPS).filter(|&x| accel.visibility.escapes(x, e.normal, to_sun)).count();
            cos * e.area * seen as f64 / SUN_SAMPLES as f64
        })
        .collect();
    if stop.into_inner() {
        Err(Interrupted)
    } else {
        Ok(lit)
    }
}

impl RowSource<SunShot> for SunRows {
    fn fill(
        &mut self,
        model: &Model,
        shot: &SunShot,
        row: &mut Row,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        row.clear();
        self.delivered = Power::ZERO;
        let lit = lit_areas(model, shot.sun, interrupted)?;
        let total: f64 = lit.iter().sum();
        if !(total > 0.0 && total.is_finite()) {
            // Nothing faces it: it delivers nothing.
            return Ok(Coverage { elements: 0.0, occluders: 0.0, escaped: 1.0 });
        }
        row.extend(lit.iter().enumerate().filter(|(_, &a)| a > 0.0).map(|(j, &a)| (ElementId(j as u32), a / total)));
        self.delivered = model.lights.suns[shot.sun].irradiance.over_area(total);
        Ok(Coverage { elements: 1.0, occluders: 0.0, escaped: 0.0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::{Irradiance, Rgb};
    use crate::formfactor::tests::{occluded_floor, FLOOR_HALF, OCCLUDER_HALF, OCCLUDER_HEIGHT};
    use crate::scene::{Named, Sun};
    use glam::DVec3;

    /// The sun overhead on [`occluded_floor`]: the occluder's shadow is its own square, so each
    /// floor element outside it presents its whole area and each inside it none, and the scene as
    /// a whole presents the floor's area (the occluder takes what its shadow loses); the row hands
    /// out those areas' shares. A sun below the horizon of every face lands nothing.
    #[test]
    fn the_sun_overhead_lights_what_it_sees_and_shadows_the_rest() {
        let mut model = occluded_floor();
        model.lights.suns.push(Sun {
            node: Named { index: 0, name: None },
            direction: DVec3::NEG_Z,
            irradiance: Irradiance(Rgb::splat(1.0)),
        });
        let lit = lit_areas(&model, 0, &crate::cancel::never).expect("never");
        let half = f64::from(OCCLUDER_HALF);
        for (e, &a) in model.mesh.elements.iter().zip(&lit) {
            let c = e.centroid;
            let in_shadow = c.z < 0.5 * f64::from(OCCLUDER_HEIGHT) && c.x.abs() < half && c.y.abs() < half;
            let want = if in_shadow { 0.0 } else { e.area };
            assert!((a - want).abs() <= 1e-12 * e.area, "element at {c}: {a} against {want}");
        }
        let total: f64 = lit.iter().sum();
        let floor = (2.0 * f64::from(FLOOR_HALF)).powi(2);
        assert!((total - floor).abs() < 1e-9, "{total} m² against the floor's {floor}");
        // The row hands each lit element its share of the lit area; the sun delivers E × that area.
        let (mut rows, mut row) = (SunRows::default(), Vec::new());
        let cov = rows.fill(&model, &SunShot { sun: 0 }, &mut row, &crate::cancel::never).expect("never");
        assert_eq!((cov.elements, cov.escaped), (1.0, 0.0));
        for &(j, w) in &row {
            assert!((w - lit[j.index()] / total).abs() < 1e-15, "element {j:?}: {w}");
        }
        assert_eq!(row.len(), lit.iter().filter(|&&a| a > 0.0).count());
        assert!((rows.delivered().0 - Rgb::splat(total)).map(f64::abs).max_channel() < 1e-9, "{:?}", rows.delivered());
        // From below the horizon of every face: nothing is lit, the shot lands nothing, and the sun
        // delivers nothing.
        model.lights.suns[0].direction = DVec3::Z;
        let cov = rows.fill(&model, &SunShot { sun: 0 }, &mut row, &crate::cancel::never).expect("never");
        assert!(row.is_empty() && rows.delivered() == Power::ZERO, "{row:?}");
        assert_eq!((cov.elements, cov.escaped), (0.0, 1.0));
    }
}
