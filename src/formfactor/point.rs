//! Rows of point and spot lights (`KHR_lights_punctual`), shot once each, exactly.
//!
//! A light of intensity `I` (W/sr per channel) shining into the weighted solid angle `Ω_L`
//! ([`light_solid_angle`]) emits `Φ = I Ω_L`. Element `j` receives the fraction
//! `Ω_j s_j V_j / Ω_L`, where `Ω_j` is the solid angle the element subtends at the light (Van
//! Oosterom & Strackee 1983), `s_j` the spot falloff toward it and `V_j` the fraction of four shadow
//! rays to it that are clear. A hemicube would alias here: a point light shoots only once, so
//! nothing averages out.

use super::{Coverage, LightShot, Row, RowSource};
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
            if crate::cancel::due(j, interrupted) {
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
    use crate::formfactor::tests::{occluded_floor, FLOOR_HALF, OCCLUDER_HALF, OCCLUDER_HEIGHT};
    use crate::scene::Named;
    use glam::DVec3;

    /// The solid angle of the rectangle `[x0, x1] × [y0, y1]` at depth `h` below a point, the
    /// coordinates taken from the foot of the perpendicular, sr: the signed sum over its corners of
    /// `C(a, b) = atan(ab / (h √(a² + b² + h²)))`, the solid angle of `[0, a] × [0, b]`.
    fn rectangle(x: [f64; 2], y: [f64; 2], h: f64) -> f64 {
        let c = |a: f64, b: f64| (a * b / (h * (a * a + b * b + h * h).sqrt())).atan();
        c(x[1], y[1]) - c(x[0], y[1]) - c(x[1], y[0]) + c(x[0], y[0])
    }

    /// A point light above [`occluded_floor`] at twice the occluder's height and off its axis by
    /// a quarter and a half of a metre: the occluder's shadow is its square scaled by 2 from the
    /// light's foot, whose edges are element edges, so every element is wholly lit or wholly in
    /// shadow. Each lit element gets its solid angle over 4π, each shadowed one nothing (and no
    /// entry), and the floor as a whole gets its closed form less the shadow's.
    #[test]
    fn a_point_light_gives_lit_elements_their_solid_angle_and_shadowed_ones_nothing() {
        let mut model = occluded_floor();
        let h = 2.0 * f64::from(OCCLUDER_HEIGHT);
        let light = DVec3::new(0.25, -0.5, h);
        model.lights.points.push(PointLight {
            node: Named { index: 0, name: None },
            position: light.as_vec3(),
            intensity: Rgb::splat(1.0),
            spot: None,
        });
        let mut row = Vec::new();
        let cov = PointLightRows.fill(&model, &LightShot { light: 0 }, &mut row, &crate::cancel::never).expect("never");
        let (f, o) = (f64::from(FLOOR_HALF), f64::from(OCCLUDER_HALF));
        // The shadow: each point q of the occluder seen from the light lands at 2q − light.
        let shadow_x = [-2.0 * o - light.x, 2.0 * o - light.x];
        let shadow_y = [-2.0 * o - light.y, 2.0 * o - light.y];
        let mut got = vec![0.0; model.mesh.elements.len()];
        for &(j, w) in &row {
            assert!(w > 0.0, "element {j:?} has an entry of {w}");
            got[j.index()] = w;
        }
        let (mut floor, mut occluder) = (0.0, 0.0);
        for (k, e) in model.mesh.elements.iter().enumerate() {
            let c = e.centroid;
            let on_floor = c.z < 0.5 * f64::from(OCCLUDER_HEIGHT);
            let inside = |r: [f64; 2], v: f64| r[0] < v && v < r[1];
            let in_shadow = on_floor && inside(shadow_x, c.x) && inside(shadow_y, c.y);
            let solid = crate::analytic::triangle_solid_angle(light, model.mesh.polygon(e));
            let want = if in_shadow { 0.0 } else { solid / (4.0 * PI) };
            assert!((got[k] - want).abs() <= 1e-12, "element at {c}: {} against {want}", got[k]);
            *(if on_floor { &mut floor } else { &mut occluder }) += got[k];
        }
        // Each rectangle from the light's foot.
        let foot = |r: [f64; 2], at: f64| [r[0] - at, r[1] - at];
        let shadow = rectangle(foot(shadow_x, light.x), foot(shadow_y, light.y), h);
        let exact_floor = (rectangle(foot([-f, f], light.x), foot([-f, f], light.y), h) - shadow) / (4.0 * PI);
        let occluder_depth = h - f64::from(OCCLUDER_HEIGHT);
        let exact_occluder = rectangle(foot([-o, o], light.x), foot([-o, o], light.y), occluder_depth) / (4.0 * PI);
        assert!((floor / exact_floor - 1.0).abs() < 1e-9, "floor {floor} against {exact_floor}");
        assert!((occluder / exact_occluder - 1.0).abs() < 1e-9, "occluder {occluder} against {exact_occluder}");
        assert!((cov.elements - (floor + occluder)).abs() < 1e-12 && cov.escaped == 1.0 - cov.elements);
    }

    /// A point light shut in a closed box standing on the floor lights nothing: the box's faces
    /// turn their backs to it, the floor outside is behind them, and the floor under the box,
    /// which it would see through the gap of a ray's lift, is buried.
    #[test]
    fn a_point_light_shut_in_a_box_lights_nothing() {
        let mut model = crate::formfactor::tests::boxed_floor();
        model.lights.points.push(PointLight {
            node: Named { index: 0, name: None },
            position: Vec3::new(0.1, 0.05, 0.5),
            intensity: Rgb::splat(1.0),
            spot: None,
        });
        let mut row = Vec::new();
        let cov = PointLightRows.fill(&model, &LightShot { light: 0 }, &mut row, &crate::cancel::never).expect("never");
        assert!(row.is_empty() && cov.elements == 0.0, "{} entries: {row:?}", row.len());
    }

    /// A hard-edged cone of half-angle θ covers `2π (1 − cos θ)`, whichever way it points: the
    /// integral is taken in the cone's own frame. A soft edge from `θ_i` to `θ_o` (the
    /// extension's falloff, quadratic in the cosine) adds a third of its band: `2π (1 − cos θ_i)
    /// + 2π (cos θ_i − cos θ_o) / 3`.
    #[test]
    fn a_spot_s_solid_angle_is_its_closed_form_whichever_way_it_points() {
        let spot = |axis: Vec3, inner: f32, outer: f32| PointLight {
            node: Named { index: 0, name: None },
            position: Vec3::ZERO,
            intensity: Rgb::splat(1.0),
            spot: Some(Spot { axis, inner, outer }),
        };
        for (inner, outer, bound) in [(0.5f32, 0.5f32, 1e-12), (1.0, 1.0, 1e-12), (3.0, 3.0, 1e-12), (0.3, 0.8, 5e-7)] {
            let (ci, co) = (f64::from(inner).cos(), f64::from(outer).cos());
            let exact = 2.0 * PI * ((1.0 - ci) + (ci - co) / 3.0);
            for axis in [Vec3::Z, Vec3::X, Vec3::new(0.6, -0.8, 0.0)] {
                let omega = light_solid_angle(&spot(axis, inner, outer));
                let error = (omega - exact).abs() / exact;
                assert!(error < bound, "{inner}..{outer} about {axis}: {omega} against {exact} ({error:e})");
            }
        }
    }
}
