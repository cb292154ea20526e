//! A ground under the scene: a diffuse plane for an object that stands on nothing (a product, a
//! duck), so that it gets the contact shadows model viewers show.
//!
//! The ground is a single-sided square facing up ([`super::sky::ZENITH`]) at the bottom of the
//! scene's bounding box, so that whatever rests on the box's floor touches it and meshing cuts the
//! ground along the contact. It reaches past the scene's footprint by [`margin`] on every side, and
//! further along each sun's shadow ([`MAX_SHADOW`]), so it catches the shadows the scene casts.

use super::{Material, MaterialTextures, Scene, Sun};
use crate::color::{Radiance, Rgb};
use glam::{DVec3, Vec3};

/// The ground's reflectance when `--ground` is given without one.
pub const DEFAULT_GROUND: f64 = 0.5;

/// The longest sun shadow the ground is stretched to catch, in scene diagonals: a sun near the
/// horizon casts shadows of unbounded length, and a ground that follows them would take every
/// element of the mesh budget.
pub const MAX_SHADOW: f64 = 4.0;

/// A scene whose height is below this fraction of its diagonal is flat: its ground goes
/// [`FLAT_GAP`] diagonals below it instead of through it (coplanar faces would fight over every
/// pixel).
const FLAT: f64 = 1e-6;
const FLAT_GAP: f64 = 1e-3;

/// How far the ground reaches past the footprint, metres: the scene's height or half its width,
/// whichever is larger. A surface standing `h` high darkens the ground under an even sky for about
/// `h` around it (at that distance it still hides the sky up to 45° of elevation on its side).
pub fn margin(height: f64, width: f64) -> f64 {
    height.max(0.5 * width)
}

/// Adds the ground of reflectance `reflectance` (grey, clamped to [0, MAX_REFLECTANCE]) under
/// `scene`, as a surface named "ground" with a material of its own, and returns the surface's
/// index; `None` for a scene with no geometry to stand on.
pub fn add_ground(scene: &mut Scene, reflectance: f64) -> Option<usize> {
    let b = scene.bounds();
    if b.is_empty() {
        return None;
    }
    let diagonal = b.diagonal();
    let height = b.max.y - b.min.y;
    let width = (b.max.x - b.min.x).max(b.max.z - b.min.z);
    let y = if height <= FLAT * diagonal { b.min.y - FLAT_GAP * diagonal.max(1e-9) } else { b.min.y };
    let m = margin(height, width).max(FLAT_GAP * diagonal);
    let (mut lo, mut hi) = (DVec3::new(b.min.x - m, y, b.min.z - m), DVec3::new(b.max.x + m, y, b.max.z + m));
    for s in &scene.lights.suns {
        let shift = shadow_shift(s, b.max.y - y, diagonal);
        lo = lo.min(lo + shift);
        hi = hi.max(hi + shift);
    }
    let material = scene.add_material(Material {
        source: None,
        reflectance: Rgb::splat(reflectance.clamp(0.0, super::MAX_REFLECTANCE)),
        emission: Radiance::default(),
        double_sided: false,
        textures: MaterialTextures::default(),
    });
    // Counter-clockwise seen from above: the front faces up.
    let corners = [(lo.x, lo.z), (lo.x, hi.z), (hi.x, hi.z), (hi.x, lo.z)];
    let positions = corners.iter().map(|&(x, z)| Vec3::new(x as f32, y as f32, z as f32)).collect();
    scene.add_surface("ground", material, positions, vec![[0, 1, 2], [0, 2, 3]]).ok()
}

/// How far along the ground the shadow of a point `height` above it falls from the point's foot,
/// under sun `s` (horizontal, metres), at most [`MAX_SHADOW`] × `diagonal`; zero for a sun at or
/// below the horizon.
fn shadow_shift(s: &Sun, height: f64, diagonal: f64) -> DVec3 {
    let d = s.direction;
    let down = -d.dot(super::sky::ZENITH);
    if down <= 0.0 || !d.is_finite() {
        return DVec3::ZERO;
    }
    let along = DVec3::new(d.x, 0.0, d.z) * (height / down);
    let cap = MAX_SHADOW * diagonal;
    if along.length() > cap {
        along.normalize_or_zero() * cap
    } else {
        along
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::Irradiance;
    use crate::scene::Named;

    fn block() -> Scene {
        let mut s = Scene::new();
        let m = s.add_material(Material::gltf_default());
        // A 1 × 2 × 1 box standing on y = 1 (only its walls matter here).
        let p = vec![
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(1.0, 3.0, 0.0),
            Vec3::new(0.0, 3.0, 1.0),
        ];
        s.add_surface("b", m, p, vec![[0, 1, 2], [0, 2, 3]]).unwrap();
        s
    }

    #[test]
    fn the_ground_lies_under_the_scene_and_faces_up() {
        let mut s = block();
        let k = add_ground(&mut s, 0.3).unwrap();
        let g = &s.surfaces[k];
        assert!(g.positions.iter().all(|p| p.y == 1.0));
        let [a, b, c] = g.triangles[0].map(|i| g.positions[i as usize]);
        assert!((b - a).cross(c - a).y > 0.0);
        assert_eq!(s.materials[g.material].reflectance, Rgb::splat(0.3));
        // Height 2 beyond the 1 × 1 footprint on every side.
        let (x0, x1) = g.positions.iter().fold((f32::MAX, f32::MIN), |(a, b), p| (a.min(p.x), b.max(p.x)));
        assert_eq!((x0, x1), (-2.0, 3.0));
    }

    #[test]
    fn the_ground_reaches_as_far_as_a_sun_shadow() {
        let mut s = block();
        // Sun 45° up, travelling towards +x: the top (2 above the ground) casts 2 further along x.
        let direction = DVec3::new(1.0, -1.0, 0.0).normalize();
        s.lights.suns.push(Sun { node: Named { index: 0, name: None }, direction, irradiance: Irradiance(Rgb::ONE) });
        let k = add_ground(&mut s, DEFAULT_GROUND).unwrap();
        let x1 = s.surfaces[k].positions.iter().map(|p| p.x).fold(f32::MIN, f32::max);
        assert!((x1 - 5.0).abs() < 1e-5, "{x1}");
        // A sun grazing the horizon is capped.
        let mut low = block();
        let direction = DVec3::new(1.0, -1e-9, 0.0).normalize();
        low.lights.suns.push(Sun { node: Named { index: 0, name: None }, direction, irradiance: Irradiance(Rgb::ONE) });
        let diagonal = low.bounds().diagonal();
        let k = add_ground(&mut low, DEFAULT_GROUND).unwrap();
        let s = low;
        let x1 = s.surfaces[k].positions.iter().map(|p| p.x).fold(f32::MIN, f32::max);
        assert!(f64::from(x1) < 3.0 + MAX_SHADOW * diagonal + 1e-3, "{x1}");
        assert!(add_ground(&mut Scene::new(), 0.5).is_none());
    }
}
