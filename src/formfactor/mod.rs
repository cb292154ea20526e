//! Form-factor row sources: for one shooter, the fraction of its power that lands on each element.
//!
//! Progressive refinement needs one row of the form-factor matrix per shot, `F_ij` for the shooter
//! `i` and every element `j`, never the whole matrix. A [`RowSource`] fills that row, says how much
//! of the shooter's power it accounted for ([`Coverage`]: on elements, absorbed by non-radiating
//! backs, escaped), and stops early when its interrupt check fires. The solver turns the row into
//! received power the same way for every source ([`crate::solver`]), so each source only answers
//! a geometric question.
//!
//! Patch shooters ([`PatchShot`]) use the method the job asks for ([`FormFactors`], one file each):
//! * [`hemicube`] — one hemicube at a point of the patch (Cohen & Greenberg 1985);
//! * [`hybrid`] — the hemicube, with exact factors for receivers near the patch (Baum, Rushmeier &
//!   Winget 1989);
//! * [`raycast`] — exact factors for every receiver, no hemicube.
//!
//! Point lights ([`LightShot`]) are shot once each, exactly, by [`point`]; directional lights
//! ([`SunShot`]) by [`sun`], and the sky ([`SkyShot`]) by [`sky`], whose power is what they
//! deliver to the scene (known once their row is).
//!
//! Invariant of every source: the row's entries are non-negative and `Σ_j F_ij + occluders +
//! escaped = 1` (to rounding), so no shot creates or loses energy.

pub mod hemicube;
pub mod hybrid;
pub mod point;
pub mod raycast;
pub mod sky;
pub mod sun;

pub use crate::hemicube::{Coverage, Resolution};

use crate::accel::Visibility;
use crate::cancel::{Interrupt, Interrupted};
use crate::mesh::{Element, ElementId, PatchId};
use crate::model::Model;
use glam::DVec3;
use serde::{Deserialize, Serialize};

/// One row: `(j, F_ij)` for the elements that receive anything. Reused from shot to shot.
pub type Row = Vec<(ElementId, f64)>;

/// Fills rows for one kind of shooter.
pub trait RowSource<S>: Send {
    /// Replaces `row` with the fractions of the shooter's power landing on each element, and
    /// returns where the rest went. On interruption the row is left empty.
    fn fill(
        &mut self,
        model: &Model,
        shooter: &S,
        row: &mut Row,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted>;
}

/// One shot of a shooting patch, as the solver chose it.
#[derive(Clone, Copy, Debug)]
pub struct PatchShot<'a> {
    pub patch: PatchId,
    /// The point of the patch the shot looks from (on its surface), metres, and its unit normal.
    pub point: DVec3,
    pub normal: DVec3,
    /// Rotation of the hemicube about the normal, radians.
    pub turn: f64,
    /// Pixel grid of the hemicube for this shot's power.
    pub resolution: Resolution,
    /// Per member element of the patch ([`crate::mesh::Mesh::patch_members`] order): the share of
    /// the patch's power each holds, as its radiosity channel sum `B_e` (0 if it holds none).
    pub member_radiosity: &'a [f64],
    /// `Σ_e max(B_e A_e, 0)` over the members, W (channel sum): the patch's power as spread.
    pub member_power: f64,
}

/// One shot of point light `light` (an index into the model's [`crate::scene::Lights::points`]).
#[derive(Clone, Copy, Debug)]
pub struct LightShot {
    pub light: usize,
}

/// The one shot of directional light `sun` (an index into the model's
/// [`crate::scene::Lights::suns`]).
#[derive(Clone, Copy, Debug)]
pub struct SunShot {
    pub sun: usize,
}

/// The one shot of the model's sky.
#[derive(Clone, Copy, Debug)]
pub struct SkyShot;

/// Form factor methods for patch shooters (`--form-factors`). Adding one is one file in this
/// module and one arm in [`FormFactors::source`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum FormFactors {
    /// One hemicube per shot, at a point of the shooter.
    Hemicube,
    /// The hemicube, except for receivers near the shooter (closer than [`NEAR_FIELD`] times the
    /// larger of their sizes): those get the exact factor from their centroid to the shooter's
    /// polygon (Lambert's contour integral) times a ray-cast visibility fraction, through
    /// reciprocity (Baum, Rushmeier & Winget 1989; Wallace, Elmquist & Haines 1989).
    #[default]
    Hybrid,
    /// Every receiver as `Hybrid` treats near ones: no hemicube at all.
    Raycast,
}

impl FormFactors {
    /// The row source of this method for `model`, with hemicubes of `resolution`.
    pub fn source<'s>(self, model: &Model, resolution: usize) -> Box<dyn for<'a> RowSource<PatchShot<'a>> + 's> {
        match self {
            FormFactors::Hemicube => Box::new(hemicube::HemicubeRows::new(model, resolution)),
            FormFactors::Hybrid => Box::new(hybrid::HybridRows::new(model, resolution)),
            FormFactors::Raycast => Box::new(raycast::RaycastRows::new(model)),
        }
    }
}

/// Receivers within this many shooter (or receiver) sizes of the shooter's centre are treated as
/// near field by [`FormFactors::Hybrid`]: there the one-point hemicube is off by tens of per cent
/// (a 0.1 × 0.1 element touching a unit shooter's edge gets 0.122 instead of 0.461, by exact
/// contour integrals), while two sizes away the point-source error is a few per cent and falls as
/// 1/d².
pub const NEAR_FIELD: f64 = 2.0;

/// The eye is lifted off the shooter by this fraction of the shooter's size (√area), so coplanar
/// neighbours fall below its tangent plane instead of z-fighting on the horizon.
pub const EYE_LIFT: f64 = 1e-4;

/// Whether receiver `e` (of size `√A_e`) lies in the near field of a patch of size `size_p`
/// centred at `centre`.
pub(crate) fn is_near(e: &Element, centre: DVec3, size_p: f64) -> bool {
    (e.centroid - centre).length_squared() <= (NEAR_FIELD * size_p.max(e.area.sqrt())).powi(2)
}

/// The form factor from receiver `e`'s centroid to a source element (centroid `c`, normal `n`,
/// polygon `corners`): the exact unoccluded point-to-polygon factor (Baum et al. 1989) times one
/// shadow ray between the centroids (Wallace et al. 1989); zero unless each faces the other.
pub(crate) fn element_factor(vis: &Visibility, e: &Element, c: DVec3, n: DVec3, corners: &[DVec3; 3]) -> f64 {
    let to = c - e.centroid;
    if n.dot(to) >= 0.0 || e.normal.dot(to) <= 0.0 {
        return 0.0;
    }
    let poly = crate::analytic::clip_to_hemisphere(e.centroid, e.normal, corners);
    if poly.len() < 3 {
        return 0.0;
    }
    let unoccluded = crate::analytic::point_to_polygon(e.centroid, e.normal, &poly);
    if unoccluded > 0.0 && vis.clear(e.centroid, e.normal, c, n) {
        unoccluded
    } else {
        0.0
    }
}

/// The centroids of the `n²` triangles of the subdivision of triangle `p` into `n` strips along
/// each edge: points spread evenly over it, each standing for `1/n²` of its area (the midpoint
/// rule of the subdivision).
pub(crate) fn spread_points(p: &[DVec3; 3], n: usize) -> impl Iterator<Item = DVec3> + '_ {
    let step = 1.0 / n as f64;
    (0..n).flat_map(move |i| {
        (0..n - i).flat_map(move |j| {
            let up = [(i as f64 + 1.0 / 3.0) * step, (j as f64 + 1.0 / 3.0) * step];
            let down = (i + j + 1 < n).then_some([(i as f64 + 2.0 / 3.0) * step, (j as f64 + 2.0 / 3.0) * step]);
            std::iter::once(up).chain(down).map(move |[a, b]| p[0] + (p[1] - p[0]) * a + (p[2] - p[0]) * b)
        })
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::color::{Radiance, Rgb};
    use crate::mesh::{MeshSettings, PatchId};
    use crate::scene::{Material, Scene};
    use glam::Vec3;

    /// Half the side of [`occluded_floor`]'s floor and of its occluder, m, and the occluder's height.
    pub(crate) const FLOOR_HALF: f32 = 2.0;
    pub(crate) const OCCLUDER_HALF: f32 = 0.25;
    pub(crate) const OCCLUDER_HEIGHT: f32 = 1.0;

    /// A grid of `nu × nv` quads (two triangles each) spanning `o + [0, 1] u + [0, 1] v`, facing
    /// `u × v`.
    pub(crate) fn grid(s: &mut Scene, material: usize, o: Vec3, (u, nu): (Vec3, u32), (v, nv): (Vec3, u32)) {
        let at = |i: u32, j: u32| o + u * (i as f32 / nu as f32) + v * (j as f32 / nv as f32);
        let positions = (0..=nu).flat_map(|i| (0..=nv).map(move |j| at(i, j))).collect();
        let triangles = (0..nu)
            .flat_map(|i| (0..nv).map(move |j| i * (nv + 1) + j))
            .flat_map(|a| [[a, a + nv + 1, a + nv + 2], [a, a + nv + 2, a + 1]])
            .collect();
        s.add_surface("grid", material, positions, triangles).expect("in-range indices");
    }

    /// A grey material, ρ = 0.5.
    pub(crate) fn grey(s: &mut Scene) -> usize {
        s.add_material(Material {
            source: None,
            reflectance: Rgb::splat(0.5),
            emission: Radiance(Rgb::ZERO),
            double_sided: false,
            textures: Default::default(),
        })
    }

    /// A unit floor facing up, a unit ceiling 1 m above it facing down and a unit wall standing on
    /// the floor's edge x = 0 facing +x, each of 8 × 8 quads kept as they are (more triangles than
    /// the element budget), in patches of 4 elements; and the floor patch by the middle of the
    /// wall's foot. The ceiling is beyond that patch's near field, most of the wall within it.
    pub(crate) fn floor_by_a_wall() -> (crate::model::Model, PatchId) {
        let mut s = Scene::new();
        let m = grey(&mut s);
        grid(&mut s, m, Vec3::ZERO, (Vec3::X, 8), (Vec3::Y, 8));
        grid(&mut s, m, Vec3::Z, (Vec3::Y, 8), (Vec3::X, 8));
        grid(&mut s, m, Vec3::ZERO, (Vec3::Y, 8), (Vec3::Z, 8));
        let model = crate::model::Model::of(&s, &MeshSettings { elements_per_patch: 4, ..MeshSettings::new(256) });
        let mesh = &model.mesh;
        assert_eq!(mesh.elements.len(), 3 * 128, "the input's own triangles");
        let foot = DVec3::new(0.0, 0.5, 0.0);
        let nearest = (0..mesh.elements.len())
            .filter(|&j| mesh.elements[j].normal.z > 0.5)
            .min_by(|&a, &b| {
                let d = |j: usize| (mesh.elements[j].centroid - foot).length();
                d(a).total_cmp(&d(b))
            })
            .expect("floor elements");
        let p = mesh.elements[nearest].patch;
        let size_p = mesh.patches[p.index()].area.sqrt();
        assert!(size_p < 0.4, "the ceiling is beyond the patch's near field: size {size_p}");
        (model, p)
    }

    /// A shot of patch `p` lit evenly (`ones`, one per member), from its centroid.
    pub(crate) fn from_centre<'a>(model: &crate::model::Model, p: PatchId, ones: &'a [f64]) -> PatchShot<'a> {
        let patch = &model.mesh.patches[p.index()];
        PatchShot {
            patch: p,
            point: patch.centroid,
            normal: patch.normal,
            turn: 0.0,
            resolution: Resolution::Full,
            member_radiosity: ones,
            member_power: patch.area,
        }
    }

    /// The factor from patch `p` to `polygon`, `(1/A_p) ∫_p F_{dA→polygon} dA`: exact point
    /// factors averaged over 256 points of each member element.
    pub(crate) fn patch_factor(mesh: &crate::mesh::Mesh, p: PatchId, polygon: &[DVec3]) -> f64 {
        let (mut sum, mut area) = (0.0, 0.0);
        for &e in mesh.patch_members(p) {
            let el = &mesh.elements[e as usize];
            let points: Vec<DVec3> = spread_points(&mesh.polygon(el), 16).collect();
            let mean = points.iter().map(|&x| crate::analytic::point_to_polygon(x, el.normal, polygon)).sum::<f64>()
                / points.len() as f64;
            sum += mean * el.area;
            area += el.area;
        }
        sum / area
    }

    /// Over the wall elements of [`floor_by_a_wall`], the relative L1 error of `row`'s factors
    /// from patch `p` against [`patch_factor`]: `Σ_j |F_j − F̂_j| / Σ_j F̂_j`.
    pub(crate) fn wall_error(model: &crate::model::Model, p: PatchId, row: &Row) -> f64 {
        let mesh = &model.mesh;
        let mut got = vec![0.0; mesh.elements.len()];
        for &(j, f) in row {
            got[j.index()] += f;
        }
        let (mut off, mut total) = (0.0, 0.0);
        for (j, e) in mesh.elements.iter().enumerate() {
            if e.normal.x > 0.5 {
                let exact = patch_factor(mesh, p, &mesh.polygon(e));
                off += (got[j] - exact).abs();
                total += exact;
            }
        }
        off / total
    }

    /// A square of half-side `half` centred on the z axis at height `z`, facing +z, in `n × n` quads.
    pub(crate) fn square(s: &mut Scene, material: usize, half: f32, n: u32, z: f32) {
        let side = 2.0 * half;
        grid(s, material, Vec3::new(-half, -half, z), (Vec3::X * side, n), (Vec3::Y * side, n));
    }

    /// The 4 m floor of [`occluded_floor`] with a closed 1 m box standing on it, centred at the
    /// origin (2 × 2 quads a face, each facing out): the floor under the box is buried.
    pub(crate) fn boxed_floor() -> crate::model::Model {
        let mut s = Scene::new();
        let m = grey(&mut s);
        square(&mut s, m, FLOOR_HALF, 16, 0.0);
        let (x, y, z) = (Vec3::X, Vec3::Y, Vec3::Z);
        let c = Vec3::new(-0.5, -0.5, 0.0);
        // Each face's (u, v) ordered so that u × v points out.
        for (o, u, v) in [(c, y, x), (c + z, x, y), (c, z, y), (c + x, y, z), (c, x, z), (c + y, z, x)] {
            grid(&mut s, m, o, (u, 2), (v, 2));
        }
        let model = crate::model::Model::of(&s, &MeshSettings::new(256));
        let buried = (0..model.mesh.elements.len()).filter(|&j| model.accel.is_buried(ElementId(j as u32))).count();
        assert!(buried >= 2 * 4 * 4, "{buried} buried: the floor under the box");
        model
    }

    /// A 4 m floor of 0.25 m quads facing up at z = 0, under a 0.5 m square facing up at
    /// [`OCCLUDER_HEIGHT`], both grey and each meshed into its own triangles (there are more of
    /// them than the element budget, so none is split): a point light at twice the occluder's
    /// height above a corner of the floor's grid, or the sun overhead, casts a shadow whose edges
    /// are element edges, so every floor element is wholly lit or wholly in shadow.
    pub(crate) fn occluded_floor() -> crate::model::Model {
        let mut s = Scene::new();
        let grey = grey(&mut s);
        square(&mut s, grey, FLOOR_HALF, 16, 0.0);
        square(&mut s, grey, OCCLUDER_HALF, 2, OCCLUDER_HEIGHT);
        let model = crate::model::Model::of(&s, &MeshSettings::new(256));
        assert_eq!(model.mesh.elements.len(), 2 * 16 * 16 + 2 * 2 * 2, "the input's own triangles");
        model
    }

    /// The centroids of the `n²` lattice triangles, built from their corners: the `(i, j)` "up"
    /// triangle has barycentric corners `(i, j)`, `(i+1, j)`, `(i, j+1)` (in strips), the "down" one
    /// `(i+1, j)`, `(i, j+1)`, `(i+1, j+1)` while it stays inside.
    fn lattice_centroids(p: &[DVec3; 3], n: usize) -> Vec<DVec3> {
        let at = |a: usize, b: usize| {
            let (a, b) = (a as f64 / n as f64, b as f64 / n as f64);
            p[0] * (1.0 - a - b) + p[1] * a + p[2] * b
        };
        let mut out = Vec::new();
        for i in 0..n {
            for j in 0..n - i {
                out.push((at(i, j) + at(i + 1, j) + at(i, j + 1)) / 3.0);
                if i + j + 1 < n {
                    out.push((at(i + 1, j) + at(i, j + 1) + at(i + 1, j + 1)) / 3.0);
                }
            }
        }
        out
    }

    #[test]
    fn spread_points_are_the_subdivision_centroids() {
        let p = [DVec3::new(0.3, -1.0, 2.0), DVec3::new(2.5, 0.5, 1.0), DVec3::new(-0.5, 1.5, 0.25)];
        for n in 1..=6 {
            let mut left: Vec<DVec3> = spread_points(&p, n).collect();
            assert_eq!(left.len(), n * n, "n = {n}");
            // Points are 1/(3n) of an edge apart at least, so each has one match.
            for w in lattice_centroids(&p, n) {
                let k = left.iter().position(|g| (*g - w).length() < 1e-12);
                assert!(k.is_some(), "n = {n}: no point at {w}");
                left.swap_remove(k.unwrap_or_default());
            }
        }
    }

    #[test]
    fn the_sample_counts_are_the_points_spread() {
        let p = [DVec3::ZERO, DVec3::X, DVec3::Y];
        assert_eq!(spread_points(&p, sun::SUN_STRIPS).count(), sun::SUN_SAMPLES);
    }
}
