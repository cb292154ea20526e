//! The sky's row: every element receives the sky it sees, in one shot.
//!
//! A sky `L(ω) = L₀ g(ω)` ([`crate::scene::Sky`]) gives element `j` (unit normal `n_j`) the
//! irradiance `H_j = L₀ ∫ g(ω) max(0, n_j·ω) V_j(ω) dω`, `V_j` = 1 where the direction is open to
//! the sky. It is estimated as
//!
//! `H_j = L₀ G(n_j) Σ_k g(ω_k) V_j(ω_k) / Σ_k g(ω_k)`,
//!
//! `G(n) = ∫ g max(0, n·ω) dω` the closed form for the whole sky ([`crate::scene::Sky::open_factor`]),
//! over [`sky_rays`] (at most [`SKY_RAYS`]) cosine-distributed directions `ω_k` about `n_j` (a Fibonacci spiral, turned
//! about the normal by an angle of the element's own), each traced from one of the element's
//! spread sample points: a ratio of the sky seen to the sky there is, so that an unoccluded
//! element gets its closed form exactly (a plate under a uniform sky shows `B = ρπL₀`) and only
//! the occluded part is sampled. The sky's power is what it delivers, `Φ = Σ_j H_j A_j`; its row
//! `F_j = H_j A_j / Φ` lands whole, and what is reflected out of the scene afterwards escapes back
//! to it.
//!
//! Rays, not the shooting patches' hemicubes, find what each element sees of the sky: a hemicube's
//! empty pixels do tell which directions escape, but from one point per shooting patch and only
//! when that patch shoots — after it has been lit, which under a sky is all at once — so the sky's
//! shading would have the patches' resolution, not the elements', and every patch would need a
//! hemicube of its own before the first shot. The rays give every element its own sky at a fixed
//! cost per element, and any sky distribution is one weight per ray.

use super::{spread_points, Coverage, Row, RowSource, SkyShot};
use crate::accel::visibility::hemisphere_directions;
use crate::cancel::{Interrupt, Interrupted};
use crate::color::Power;
use crate::mesh::ElementId;
use crate::model::Model;
use crate::scene::Sky;
use glam::DVec3;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// Rays per element, at most. The visible fraction of a partly occluded element is a quadrature over this
/// many directions, whose error falls about as `SKY_RAYS^(−3/4)` for an occluder with a straight
/// edge (a low-discrepancy set); the measurements behind the number are in the README
/// ("Sun and sky").
pub const SKY_RAYS: usize = 256;

/// Rays per shot, at most: beyond `SKY_RAY_BUDGET / SKY_RAYS` elements each gets fewer rays (down
/// to [`MIN_SKY_RAYS`]), so the one sky shot of a mesh far over the default budget (a scan of
/// millions of triangles, none split) stays within a few times the cost of the default mesh's.
pub const SKY_RAY_BUDGET: usize = SKY_RAYS * 20_000;
pub const MIN_SKY_RAYS: usize = 16;

/// Rays per element for a mesh of `elements` elements.
pub fn sky_rays(elements: usize) -> usize {
    (SKY_RAY_BUDGET / elements.max(1)).clamp(MIN_SKY_RAYS, SKY_RAYS)
}

/// Sample points per element the rays start from, as strips along each edge (see
/// [`super::spread_points`]); ray `k` starts from point `k mod SKY_ORIGINS`.
const SKY_STRIPS: usize = 4;
const SKY_ORIGINS: usize = SKY_STRIPS * SKY_STRIPS;

/// The turn of element `j`'s spiral about its normal, radians: a golden-ratio (Weyl) sequence, so
/// neighbouring elements sample different directions and their errors do not line up into bands,
/// while the same mesh always gets the same rays.
fn turn(j: usize) -> f64 {
    const GOLDEN: f64 = 0.618_033_988_749_894_9;
    (j as f64 * GOLDEN).fract() * std::f64::consts::TAU
}

/// The tangents `(t_x, t_y)` element `j`'s spiral is laid out in about its unit normal `n`: a
/// right-handed orthonormal frame with `n`, turned by [`turn`]`(j)` from `n`'s own, so the
/// directions keep their cosine distribution.
fn tangents(n: DVec3, j: usize) -> (DVec3, DVec3) {
    let (ux, uy) = n.any_orthonormal_pair();
    let (sin, cos) = turn(j).sin_cos();
    (ux * cos + uy * sin, uy * cos - ux * sin)
}

/// The sky row source; keeps the power its last row delivers.
pub struct SkyRows {
    /// Cosine-distributed directions about +z.
    directions: Vec<DVec3>,
    delivered: Power,
}

impl Default for SkyRows {
    fn default() -> Self {
        SkyRows { directions: Vec::new(), delivered: Power::ZERO }
    }
}

impl SkyRows {
    /// The power the last filled row hands out, W: what the sky delivers to the scene.
    pub fn delivered(&self) -> Power {
        self.delivered
    }

    /// `∫ g max(0, n·ω) V dω` seen by every element (sr; the irradiance per unit of the sky's
    /// scale), or `Err` when interrupted. Buried elements see nothing.
    pub fn sky_factors(
        &mut self,
        model: &Model,
        sky: &Sky,
        interrupted: Interrupt<'_>,
    ) -> Result<Vec<f64>, Interrupted> {
        let (mesh, accel) = (&model.mesh, &model.accel);
        let rays = sky_rays(mesh.elements.len());
        if self.directions.len() != rays {
            self.directions = hemisphere_directions(rays);
        }
        let directions = &self.directions;
        let stop = AtomicBool::new(false);
        let factors = mesh
            .elements
            .par_iter()
            .enumerate()
            .map(|(j, e)| {
                if crate::cancel::due(j, interrupted) {
                    stop.store(true, Ordering::Relaxed);
                }
                let open = sky.open_factor(e.normal);
                if open <= 0.0 || accel.is_buried(ElementId(j as u32)) || stop.load(Ordering::Relaxed) {
                    return 0.0;
                }
                let (tx, ty) = tangents(e.normal, j);
                let origins: Vec<DVec3> = spread_points(&mesh.polygon(e), SKY_STRIPS).collect();
                let (mut seen, mut all) = (0.0, 0.0);
                for (k, d) in directions.iter().enumerate() {
                    let dir = tx * d.x + ty * d.y + e.normal * d.z;
                    let g = sky.shape(dir);
                    if g <= 0.0 {
                        continue;
                    }
                    all += g;
                    if accel.visibility.escapes(origins[k % SKY_ORIGINS], e.normal, dir) {
                        seen += g;
                    }
                }
                if all > 0.0 {
                    open * seen / all
                } else {
                    0.0
                }
            })
            .collect();
        if stop.into_inner() {
            Err(Interrupted)
        } else {
            Ok(factors)
        }
    }
}

impl RowSource<SkyShot> for SkyRows {
    fn fill(
        &mut self,
        model: &Model,
        _shot: &SkyShot,
        row: &mut Row,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        row.clear();
        self.delivered = Power::ZERO;
        let Some(sky) = model.lights.sky else {
            return Ok(Coverage { elements: 0.0, occluders: 0.0, escaped: 1.0 });
        };
        let factors = self.sky_factors(model, &sky, interrupted)?;
        let mesh = &model.mesh;
        // Σ_j A_j ∫ g cos V dω, m² sr.
        let total: f64 = factors.iter().zip(&mesh.elements).map(|(f, e)| f * e.area).sum();
        if !(total > 0.0 && total.is_finite()) {
            return Ok(Coverage { elements: 0.0, occluders: 0.0, escaped: 1.0 });
        }
        row.extend(
            factors
                .iter()
                .zip(&mesh.elements)
                .enumerate()
                .filter(|(_, (&f, _))| f > 0.0)
                .map(|(j, (f, e))| (ElementId(j as u32), f * e.area / total)),
        );
        self.delivered = Power(sky.scale().0 * total);
        Ok(Coverage { elements: 1.0, occluders: 0.0, escaped: 0.0 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analytic::point_to_polygon;
    use crate::color::Radiance;
    use crate::formfactor::tests::{grey, grid};
    use crate::mesh::MeshSettings;
    use crate::scene::Scene;
    use glam::Vec3;
    use std::collections::BTreeMap;
    use std::f64::consts::PI;

    #[test]
    fn each_element_s_tangents_are_an_orthonormal_frame_turned_by_its_own_angle() {
        for n in [DVec3::Z, DVec3::NEG_Y, DVec3::new(0.48, -0.6, 0.64)] {
            let (x0, _) = tangents(n, 0);
            for j in [0, 1, 2, 7, 1000] {
                let (tx, ty) = tangents(n, j);
                for (a, b, want) in [(tx, tx, 1.0), (ty, ty, 1.0), (tx, ty, 0.0), (tx, n, 0.0), (ty, n, 0.0)] {
                    assert!((a.dot(b) - want).abs() < 1e-12, "n {n}, j {j}: {a}·{b}");
                }
                assert!((tx.cross(ty) - n).length() < 1e-12, "n {n}, j {j}: right-handed");
                let turned = x0.dot(tx).clamp(-1.0, 1.0).acos();
                let want = turn(j).min(std::f64::consts::TAU - turn(j));
                assert!((turned - want).abs() < 1e-6, "n {n}, j {j}: turned {turned} against {want}");
            }
        }
    }

    /// A 4 m × 2 m floor of 0.25 m quads facing up from the foot of a 1 m wall (44 m long, its
    /// middle behind the floor) that faces it, and a small plate just under the floor facing it (no
    /// sky there), under a uniform sky. The row leaves that plate out. Floor element `j` sees
    /// `π (1 − F_j,wall)` of it, `F_j,wall` its mean point-to-wall factor (exact at each point,
    /// averaged over 64 points). The rays' mean error over the floor is small, and since each
    /// element turns its spiral by its own angle, the errors of the elements along a line parallel
    /// to the wall (which all see the same wall) do not line up: their mean is well below a single
    /// element's error.
    #[test]
    fn the_sky_seen_past_a_wall_is_close_on_average_and_its_errors_do_not_line_up() {
        let mut s = Scene::new();
        let m = grey(&mut s);
        grid(&mut s, m, Vec3::ZERO, (Vec3::X * 4.0, 16), (Vec3::Y * 2.0, 8));
        let (wall_o, wall_u, wall_v) = (Vec3::new(-20.0, 0.0, 0.0), Vec3::Z, Vec3::X * 44.0);
        grid(&mut s, m, wall_o, (wall_u, 1), (wall_v, 1));
        // Just under the floor, facing it: no sky at all.
        grid(&mut s, m, Vec3::new(1.875, 0.875, -0.02), (Vec3::X * 0.25, 1), (Vec3::Y * 0.25, 1));
        let mut model = crate::model::Model::of(&s, &MeshSettings::new(128));
        assert_eq!(model.mesh.elements.len(), 2 * 16 * 8 + 2 + 2, "the input's own triangles");
        let sky = Sky::Uniform(Radiance(crate::color::Rgb::ONE));
        model.lights.sky = Some(sky);
        let factors = SkyRows::default().sky_factors(&model, &sky, &crate::cancel::never).expect("never");
        // The row hands each element that sees the sky its share of what the sky delivers, and
        // has no entry for the rest.
        let mut row = Vec::new();
        let cov = SkyRows::default().fill(&model, &SkyShot, &mut row, &crate::cancel::never).expect("never");
        assert_eq!((cov.elements, cov.escaped), (1.0, 0.0));
        let total: f64 = factors.iter().zip(&model.mesh.elements).map(|(f, e)| f * e.area).sum();
        let seeing: Vec<usize> = (0..factors.len()).filter(|&j| factors[j] > 0.0).collect();
        assert_eq!(seeing.len(), factors.len() - 2, "all but the two under the floor see the sky");
        assert_eq!(row.iter().map(|&(j, _)| j.index()).collect::<Vec<_>>(), seeing);
        for &(j, w) in &row {
            let want = factors[j.index()] * model.mesh.elements[j.index()].area / total;
            assert!((w - want).abs() <= 1e-15, "element {j:?}: {w} against {want}");
        }
        let wall: Vec<DVec3> =
            [wall_o, wall_o + wall_u, wall_o + wall_u + wall_v, wall_o + wall_v].map(|p| p.as_dvec3()).to_vec();
        // Per line of centroids parallel to the wall: the errors of its elements.
        let mut lines: BTreeMap<i64, Vec<f64>> = BTreeMap::new();
        for (e, &f) in model.mesh.elements.iter().zip(&factors) {
            if e.normal.z < 0.5 || e.centroid.z < 0.0 {
                continue;
            }
            let points: Vec<DVec3> = spread_points(&model.mesh.polygon(e), 8).collect();
            let to_wall =
                points.iter().map(|&p| point_to_polygon(p, e.normal, &wall)).sum::<f64>() / points.len() as f64;
            let exact = PI * (1.0 - to_wall);
            lines.entry((e.centroid.y * 1e6).round() as i64).or_default().push(f / exact - 1.0);
        }
        let all: Vec<f64> = lines.values().flatten().copied().collect();
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let line_means: Vec<f64> = lines.values().map(|v| mean(v)).collect();
        let (bias, element_rms, line_rms) = (mean(&all), rms(&all), rms(&line_means));
        // Measured: bias 1.2e-3, element RMS 8.0e-3, line-mean RMS 3.0e-3 (the same spiral for every
        // element: 5.6e-3, 1.2e-2 and 1.2e-2, the lines no better than one element).
        assert_eq!(lines.len(), 16);
        assert!(bias.abs() < 2.5e-3, "bias {bias}");
        assert!(element_rms < 1.6e-2, "element RMS {element_rms}");
        assert!(line_rms < 0.6 * element_rms, "line-mean RMS {line_rms} against {element_rms} per element");
    }

    /// What is buried gets no sky: the floor under a box standing on it (a ray lifted off it
    /// starts inside the box, whose faces turn their backs to it), and a floor under a panel
    /// 1 mm above it, a cover (rays near the horizon would leave through the gap); the floor
    /// outside sees sky.
    #[test]
    fn a_buried_floor_gets_no_sky() {
        let covered = {
            let mut s = Scene::new();
            let m = grey(&mut s);
            crate::formfactor::tests::square(&mut s, m, 0.5, 4, 0.0);
            crate::formfactor::tests::square(&mut s, m, 0.2, 1, 1e-3);
            crate::model::Model::of(&s, &MeshSettings::new(512))
        };
        let sky = Sky::Uniform(Radiance(crate::color::Rgb::ONE));
        for (name, model) in [("box", crate::formfactor::tests::boxed_floor()), ("cover", covered)] {
            let factors = SkyRows::default().sky_factors(&model, &sky, &crate::cancel::never).expect("never");
            let buried = |j: usize| model.accel.is_buried(ElementId(j as u32));
            let count = (0..factors.len()).filter(|&j| buried(j)).count();
            assert!(count > 0, "{name}: nothing buried");
            for (j, f) in factors.iter().enumerate().filter(|&(j, _)| buried(j)) {
                assert_eq!(*f, 0.0, "{name}: buried element {j}");
            }
            let lit = (0..factors.len()).filter(|&j| !buried(j) && factors[j] > 0.0).count();
            assert!(lit > count, "{name}: {lit} elements see the sky, {count} buried");
        }
    }

    /// A plate facing all but straight down under the overcast sky: its open factor is positive
    /// (a sliver of sky a milliradian wide past its horizon), but none of its rays reaches that
    /// sliver, so every ray meets sky of weight zero. Its factor is zero, not 0/0, and the sky's
    /// shot lands nothing.
    #[test]
    fn a_plate_that_sees_only_a_sliver_of_sky_gets_a_finite_factor_and_lands_nothing() {
        let mut s = Scene::new();
        let m = grey(&mut s);
        grid(&mut s, m, Vec3::ZERO, (Vec3::X, 1), (Vec3::new(0.0, 1e-3, 1.0), 1));
        let mut model = crate::model::Model::of(&s, &MeshSettings::new(1));
        let sky = Sky::Overcast(Radiance(crate::color::Rgb::ONE));
        let factors = SkyRows::default().sky_factors(&model, &sky, &crate::cancel::never).expect("never");
        assert_eq!(factors.len(), 2, "the input's own triangles");
        for (e, f) in model.mesh.elements.iter().zip(&factors) {
            let open = sky.open_factor(e.normal);
            assert!(open > 0.0 && open < 1e-5, "open factor {open}");
            assert!(f.is_finite() && (0.0..=open).contains(f), "factor {f} against {open}");
        }
        // So its shot lands nothing: all of it is accounted as escaped, and it delivers nothing.
        let (mut rows, mut row) = (SkyRows::default(), Vec::new());
        model.lights.sky = Some(sky);
        let cov = rows.fill(&model, &SkyShot, &mut row, &crate::cancel::never).expect("never");
        assert!(row.is_empty() && rows.delivered() == Power::ZERO, "{row:?}");
        assert_eq!((cov.elements, cov.escaped), (0.0, 1.0));
    }
}
