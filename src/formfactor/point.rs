//! Rows of point and spot lights (`KHR_lights_punctual`), shot once each, exactly.
//!
//! A light of intensity `I` (W/sr per channel) shining into the weighted solid angle `Ω_L`
//! ([`light_solid_angle`]) emits `Φ = I Ω_L`. Element `j` receives the fraction
//! `Ω_j s_j V_j / Ω_L`, where `Ω_j` is the solid angle the element subtends at the light (Van
//! Oosterom & Strackee 1983), `s_j` the spot falloff toward it and `V_j` the fraction of four shadow
//! rays to it that are clear. A hemicube would alias here: a point light shoots only once, so
//! nothing averages out.

use super::{Coverage, LightShot, Row, RowSource, INTERRUPT_CHECK_EVERY};
use crate::cancel::{Interrupt, Interrupted};
use crate::mesh::ElementId;
use crate::model::Model;
use crate::scene::{PointLight, Spot};
use glam::Vec3;
use std::f64::consts::PI;

/// The solid angle a point light shines into, weighted by its falloff, sr: 4π, or for a spot
/// `2π ∫ falloff(θ) sin θ dθ` (Simpson's rule; the falloff is smooth).
pub fn light_solid_angle(light: &PointLight) -> f64 {
    match light.spot {
        None => 4.0 * PI,
        Some(spot) => {
            let local = Spot { axis: Vec3::Z, ..spot };
            let outer = f64::from(spot.outer).clamp(0.0, PI);
            let n = 2000;
            let h = outer / n as f64;
            let g = |t: f64| {
                let d = Vec3::new(t.sin() as f32, 0.0, t.cos() as f32);
                f64::from(local.falloff(d)) * t.sin()
            };
            let mut sum = g(0.0) + g(outer);
            for k in 1..n {
                sum += g(k as f64 * h) * if k % 2 == 1 { 4.0 } else { 2.0 };
            }
            2.0 * PI * sum * h / 3.0
        }
    }
}

/// The point-light row source (stateless).
#[derive(Default)]
pub struct PointLightRows;

impl RowSource<LightShot> for PointLightRows {
    fn fill(
        &mut self,
        model: &Model,
        shot: &LightShot,
        row: &mut Row,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        let (mesh, accel) = (&model.mesh, &model.accel);
        let light = &model.lights.points[shot.light];
        let eye = light.position.as_dvec3();
        row.clear();
        let mut landed = 0.0f64;
        for (j, e) in mesh.elements.iter().enumerate() {
            if j % INTERRUPT_CHECK_EVERY == INTERRUPT_CHECK_EVERY - 1 && interrupted() {
                row.clear();
                return Err(Interrupted);
            }
            let to = e.centroid - eye;
            if e.normal.dot(to) >= 0.0 || accel.is_buried(ElementId(j as u32)) {
                continue;
            }
            let falloff = light.spot.map_or(1.0, |s| f64::from(s.falloff(to.normalize_or_zero().as_vec3())));
            if falloff <= 0.0 {
                continue;
            }
            let p = mesh.polygon(e);
            let omega = crate::analytic::triangle_solid_angle(eye, p);
            // Four shadow rays to the centroids of the element's midpoint subdivision.
            let (m01, m12, m20) = ((p[0] + p[1]) * 0.5, (p[1] + p[2]) * 0.5, (p[2] + p[0]) * 0.5);
            let targets =
                [(p[0] + m01 + m20) / 3.0, (m01 + p[1] + m12) / 3.0, (m20 + m12 + p[2]) / 3.0, (m01 + m12 + m20) / 3.0];
            let seen =
                targets.iter().filter(|t| accel.visibility.clear(eye, to.normalize_or_zero(), **t, e.normal)).count();
            let w = omega * falloff * seen as f64 / 4.0;
            if w > 0.0 {
                row.push((ElementId(j as u32), w));
                landed += w;
            }
        }
        // Coincident or overlapping faces (a duplicated triangle soup) can each see the light over
        // the same solid angle; the light still shines into only `total` steradians.
        let total = light_solid_angle(light);
        let scale = 1.0 / total.max(landed);
        row.iter_mut().for_each(|(_, w)| *w *= scale);
        let elements = (landed / total).min(1.0);
        Ok(Coverage { elements, occluders: 0.0, escaped: 1.0 - elements })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::Rgb;
    use crate::scene::Named;

    /// A hard-edged cone of half-angle θ covers `2π (1 − cos θ)`, whichever way it points: the
    /// integral is taken in the cone's own frame.
    #[test]
    fn a_spot_s_solid_angle_does_not_depend_on_its_axis() {
        let half = 0.5f32;
        let exact = 2.0 * PI * (1.0 - f64::from(half).cos());
        for axis in [Vec3::Z, Vec3::X, Vec3::new(0.6, -0.8, 0.0)] {
            let light = PointLight {
                node: Named { index: 0, name: None },
                position: Vec3::ZERO,
                intensity: Rgb::splat(1.0),
                spot: Some(Spot { axis, inner: half, outer: half }),
            };
            let omega = light_solid_angle(&light);
            assert!((omega - exact).abs() < 1e-3 * exact, "axis {axis}: {omega} against {exact}");
        }
    }
}
