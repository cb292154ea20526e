//! Ray-cast visibility between points of the mesh, on a BVH (obvhs: PLOC build, stack traversal).
//!
//! Used where the hemicube's centre-point visibility is not good enough: the reference solver, and
//! form factors computed at receivers. Coordinates are taken relative to the scene's centre so f32
//! keeps sub-millimetre precision in scenes of a few kilometres.

use crate::mesh::Mesh;
use glam::{DVec3, Vec3A};
use obvhs::aabb::Aabb;
use obvhs::bvh2::builder::build_bvh2_from_tris;
use obvhs::bvh2::Bvh2;
use obvhs::ray::{Ray, RayHit};
use obvhs::triangle::Triangle;
use obvhs::BvhBuildParams;
use std::time::Duration;

/// Endpoints are moved off their surfaces by this fraction of the scene size, and the segment is
/// shortened by as much at both ends, so a ray does not hit the triangles it starts or ends on.
const SURFACE_OFFSET: f64 = 1e-6;

/// Grows every box of `bvh` by `pad` on each side. A plane's faces have flat boxes (zero
/// thickness across it), which the slab test meets in a single distance, so a ray through the
/// edge between two boxes can miss both to f32 rounding; the faces themselves are then tested
/// by [`hit_distance`], which is closed at their edges, so a slightly larger box only costs a few
/// more tests. `pad` must be far above the f32 rounding of a slab distance (~1e-7 of the scene's
/// size).
fn pad_boxes(bvh: &mut Bvh2, pad: f32) {
    let pad = Vec3A::splat(pad);
    for node in &mut bvh.nodes {
        let b = *node.aabb();
        node.set_aabb(Aabb { min: b.min - pad, max: b.max + pad });
    }
}

/// Segment visibility queries against every face of a mesh.
pub struct Visibility {
    bvh: Bvh2,
    /// Faces in BVH primitive order, relative to `origin`.
    tris: Vec<Triangle>,
    origin: DVec3,
    offset: f64,
}

impl Visibility {
    pub fn new(mesh: &Mesh) -> Self {
        // The centre of the faces' bounding box, not the mean of all positions: meshing can leave
        // positions no face uses (a cut's end point projected far away), and one such point a few
        // hundred kilometres off moved the mean far enough that f32 rounding put rays behind the
        // faces they start on, burying elements in the open.
        let mut b = crate::scene::Bounds::empty();
        mesh.faces.iter().flat_map(|f| f.v).for_each(|i| b.grow(mesh.positions[i as usize]));
        let origin = if mesh.faces.is_empty() { DVec3::ZERO } else { b.center() };
        let local = |i: u32| Vec3A::from((mesh.positions[i as usize] - origin).as_vec3());
        let tris: Vec<Triangle> =
            mesh.faces.iter().map(|f| Triangle { v0: local(f.v[0]), v1: local(f.v[1]), v2: local(f.v[2]) }).collect();
        let mut bvh = build_bvh2_from_tris(&tris, BvhBuildParams::medium_build(), &mut Duration::default());
        let offset = SURFACE_OFFSET * mesh.extent.max(1e-9);
        pad_boxes(&mut bvh, offset as f32);
        let ordered = bvh.primitive_indices.iter().map(|&i| tris[i as usize]).collect();
        Visibility { bvh, tris: ordered, origin, offset }
    }

    /// Whether nothing blocks the segment between `a` (on a surface with unit normal `na`) and `b`
    /// (on a surface with normal `nb`); each endpoint is lifted off its surface along its normal.
    /// Faces are tested by [`hit_distance`], which no segment slips through at an edge: between the
    /// centroids of axis-aligned meshes they often pass exactly through the edges of a face between.
    pub fn clear(&self, a: DVec3, na: DVec3, b: DVec3, nb: DVec3) -> bool {
        let a = a + na * self.offset - self.origin;
        let b = b + nb * self.offset - self.origin;
        let d = b - a;
        let len = d.length();
        // Endpoints (nearly) together, or NaN: nothing can lie between them.
        let apart = len > 2.0 * self.offset;
        if !apart {
            return true;
        }
        let dir = (d / len).as_vec3();
        let ray = Ray::new(Vec3A::from(a.as_vec3()), Vec3A::from(dir), self.offset as f32, (len - self.offset) as f32);
        self.bvh.ray_traverse_miss(ray, |r, id| hit_distance(&self.tris[id], r))
    }

    /// Whether the ray from `a` (lifted off its surface along `na`) in unit direction `dir` leaves
    /// the scene without meeting a face: a shadow ray towards the sun or the sky.
    /// A sun straight above an axis-aligned mesh sends its rays exactly through the edges of the
    /// faces above: [`hit_distance`] lets none through a closed surface.
    pub fn escapes(&self, a: DVec3, na: DVec3, dir: DVec3) -> bool {
        let a = a + na * self.offset - self.origin;
        let ray = Ray::new(Vec3A::from(a.as_vec3()), Vec3A::from(dir.as_vec3()), self.offset as f32, f32::INFINITY);
        self.bvh.ray_traverse_miss(ray, |r, id| hit_distance(&self.tris[id], r))
    }

    /// The first face hit by the ray from `a` (lifted off its surface along `na`) in unit direction
    /// `dir`: its index in the mesh and the distance.
    pub fn first_hit(&self, a: DVec3, na: DVec3, dir: DVec3) -> Option<(usize, f64)> {
        let a = a + na * self.offset - self.origin;
        let ray = Ray::new(Vec3A::from(a.as_vec3()), Vec3A::from(dir.as_vec3()), self.offset as f32, f32::INFINITY);
        let mut hit = RayHit::none();
        self.bvh
            .ray_traverse(ray, &mut hit, |r, id| hit_distance(&self.tris[id], r))
            .then(|| (self.bvh.primitive_indices[hit.primitive_id as usize] as usize, f64::from(hit.t)))
    }
}

/// How far outside a face (in barycentric coordinates, so relative to the face's size) a ray may
/// pass and still hit it: far above the f32 rounding of the coordinates (~1e-7 of a face's size
/// at any sensible incidence) and far below anything a picture or a form factor can show.
const EDGE_TOLERANCE: f32 = 1e-5;

/// The distance along `ray` to face `tri` within `[tmin, tmax]`, or infinity (Möller & Trumbore
/// 1997, "Fast, minimum storage ray-triangle intersection", JGT 2(1)), with the face grown by
/// [`EDGE_TOLERANCE`]. The BVH crate's own test is exact to the sign bit, so a ray through the edge
/// shared by two faces can miss both (a barycentric coordinate of −0.0 counts as outside): light
/// then leaks through closed surfaces and baffles. Grown faces overlap at their shared edges
/// instead, which costs a shadow ray nothing it could see.
fn hit_distance(tri: &Triangle, ray: &Ray) -> f32 {
    let e1 = tri.v1 - tri.v0;
    let e2 = tri.v2 - tri.v0;
    let p = ray.direction.cross(e2);
    let det = e1.dot(p);
    if det == 0.0 || !det.is_finite() {
        return f32::INFINITY;
    }
    let inv = 1.0 / det;
    let s = ray.origin - tri.v0;
    let u = s.dot(p) * inv;
    let q = s.cross(e1);
    let v = ray.direction.dot(q) * inv;
    if u < -EDGE_TOLERANCE || v < -EDGE_TOLERANCE || u + v > 1.0 + EDGE_TOLERANCE {
        return f32::INFINITY;
    }
    let t = e2.dot(q) * inv;
    if t >= ray.tmin && t <= ray.tmax {
        t
    } else {
        f32::INFINITY
    }
}

/// Directions over the upper hemisphere (z up), cosine-distributed, from a Fibonacci spiral: the
/// `k`-th of `n` at radius `√((k + ½)/n)` and azimuth `k` golden angles, lifted onto the sphere.
pub(crate) fn hemisphere_directions(n: usize) -> Vec<DVec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|k| {
            let u = (k as f64 + 0.5) / n as f64;
            let r = u.sqrt();
            let phi = golden * k as f64;
            DVec3::new(r * phi.cos(), r * phi.sin(), (1.0 - u).sqrt())
        })
        .collect()
}

/// Rays per element for [`buried_elements`].
const BURIAL_RAYS: usize = 16;

/// Elements that lie inside a solid or under a cover: at least 15 of 16 cosine-distributed rays
/// from the centroid hit the non-radiating back of a single-sided face, or (if the mesh was cut
/// along its covers' outlines, [`crate::mesh::cover`]) the ray along the normal meets the back of a
/// parallel one within [`Mesh::cover_gap`]. They receive nothing and
/// cannot be seen, so display smoothing must not average them into their visible neighbours (the
/// floor under a block, the ceiling behind a light mounted just below it). `None` if `interrupted`
/// said so (polled every few thousand elements).
pub fn buried_elements(mesh: &Mesh, vis: &Visibility, interrupted: &(dyn Fn() -> bool + Sync)) -> Option<Vec<bool>> {
    use rayon::prelude::*;
    let dirs = hemisphere_directions(BURIAL_RAYS);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let buried = mesh
        .elements
        .par_iter()
        .enumerate()
        .map(|(i, e)| {
            if crate::cancel::due(i, interrupted) {
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
            }
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                return false;
            }
            // Under a cover the input was cut along: the ray along the normal meets the back of a
            // parallel one-sided face within the gap.
            if let Some(gap) = mesh.cover_gap() {
                let covered = vis.first_hit(e.centroid, e.normal, e.normal).is_some_and(|(f, t)| {
                    let face = &mesh.faces[f];
                    face.back == crate::mesh::NO_ELEMENT
                        && face.normal.dot(e.normal) > 1.0 - crate::mesh::cover::PARALLEL
                        && t <= gap
                });
                if covered {
                    return true;
                }
            }
            let (tx, ty) = e.normal.any_orthonormal_pair();
            // Buried means at most one ray escapes or sees a front: stop at the second (most
            // elements are in the open and stop after two rays).
            let mut open = 0;
            for d in &dirs {
                let dir = tx * d.x + ty * d.y + e.normal * d.z;
                let back = vis.first_hit(e.centroid, e.normal, dir).is_some_and(|(f, _)| {
                    let face = &mesh.faces[f];
                    face.back == crate::mesh::NO_ELEMENT && face.normal.dot(dir) > 0.0
                });
                if !back {
                    open += 1;
                    if open > 1 {
                        return false;
                    }
                }
            }
            true
        })
        .collect();
    (!stop.into_inner()).then_some(buried)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::{Radiance, Rgb};
    use crate::mesh::MeshSettings;
    use crate::scene::{Material, Scene};
    use glam::Vec3;

    /// A one-sided quad with these corners (in order), meshed into about `elements` elements.
    fn quad(corners: [Vec3; 4], elements: usize) -> Mesh {
        let mut s = Scene::new();
        let m = s.add_material(Material {
            source: None,
            reflectance: Rgb::splat(0.5),
            emission: Radiance::default(),
            double_sided: false,
            textures: Default::default(),
        });
        s.add_surface("wall", m, corners.to_vec(), vec![[0, 1, 2], [0, 2, 3]]).unwrap();
        Mesh::build(&s, &MeshSettings::new(elements))
    }

    /// A unit square wall in the plane x = 0, meshed into about `elements` elements.
    fn wall(elements: usize) -> Mesh {
        quad(
            [Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 0.0), Vec3::new(0.0, 1.0, 1.0), Vec3::new(0.0, 0.0, 1.0)],
            elements,
        )
    }

    #[test]
    fn a_wall_blocks_and_a_gap_does_not() {
        let v = Visibility::new(&wall(50));
        let n = DVec3::Z;
        assert!(!v.clear(DVec3::new(-1.0, 0.437, 0.611), n, DVec3::new(1.0, 0.437, 0.611), n));
        assert!(!v.clear(DVec3::new(-1.0, 0.1, 0.3), n, DVec3::new(1.0, 0.8, 0.7), n));
        assert!(v.clear(DVec3::new(-1.0, 1.5, 0.5), n, DVec3::new(1.0, 1.5, 0.5), n));
        // Points on the wall itself see each other along it (the wall does not block its own plane).
        assert!(v.clear(DVec3::new(0.0, 0.2, 0.2), DVec3::X, DVec3::new(1.0, 0.8, 0.8), DVec3::Z));
    }

    /// A position no face uses, however far away, changes nothing: every ray from a lone (tilted)
    /// wall's front escapes. With the origin at the mean of all positions, a point 10⁶ m off moved
    /// it some 10⁴ m away, where f32 rounds to millimetres and rays start behind their own face.
    #[test]
    fn an_unused_far_position_does_not_move_rays_onto_their_own_faces() {
        // The plane x = 0.1 y + 0.03 z: no coordinate is shared by all its points.
        let tilted =
            [Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.1, 1.0, 0.0), Vec3::new(0.13, 1.0, 1.0), Vec3::new(0.03, 0.0, 1.0)];
        let mut mesh = quad(tilted, 50);
        mesh.positions.push(DVec3::new(1e6, 0.0, -1e6));
        let v = Visibility::new(&mesh);
        let stuck: Vec<_> = mesh
            .elements
            .iter()
            .filter(|e| {
                let (tx, ty) = e.normal.any_orthonormal_pair();
                [e.normal, (e.normal + tx * 2.0).normalize(), (e.normal - ty * 3.0).normalize()]
                    .iter()
                    .any(|&d| !v.escapes(e.centroid, e.normal, d))
            })
            .map(|e| e.centroid)
            .collect();
        assert!(stuck.is_empty(), "{} of {} elements hit the wall they stand on", stuck.len(), mesh.elements.len());
    }

    /// Segments through the wall's edges and vertices, straight and slanted, are blocked. With
    /// the BVH crate's Möller–Trumbore face test hundreds of them slip through where two faces
    /// meet, which let light past a baffle in the ray-cast rows (`tests/it/modes.rs`); with an
    /// exact face test and unpadded boxes, as many slip between two flat boxes.
    #[test]
    fn a_wall_blocks_through_its_edges_and_vertices() {
        let mesh = wall(200);
        let v = Visibility::new(&mesh);
        let mut leaks = Vec::new();
        for f in &mesh.faces {
            let corners = f.v.map(|i| mesh.positions[i as usize]);
            let points = corners.iter().copied().chain((0..3).map(|k| (corners[k] + corners[(k + 1) % 3]) / 2.0));
            for q in points.filter(|q| q.y > 1e-9 && q.y < 1.0 - 1e-9 && q.z > 1e-9 && q.z < 1.0 - 1e-9) {
                for slant in [DVec3::ZERO, DVec3::new(0.0, 0.25, 0.5), DVec3::new(0.0, -0.5, 0.125)] {
                    let (a, b) = (q - DVec3::X + slant, q + DVec3::X - slant);
                    // Each end lifted away from the wall, along a straight segment's own line.
                    let dir = (b - a).normalize();
                    if v.clear(a, -DVec3::X, b, DVec3::X) || v.escapes(a, -DVec3::X, dir) {
                        leaks.push((q, slant));
                    }
                    if v.first_hit(a, -DVec3::X, dir).is_none() {
                        leaks.push((q, slant));
                    }
                }
            }
        }
        assert!(
            leaks.is_empty(),
            "{} segments through the wall's edges pass: {:?}",
            leaks.len(),
            &leaks[..leaks.len().min(4)]
        );
    }
}
