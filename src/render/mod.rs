//! Camera rendering of a solved mesh: linear radiance per pixel.
//!
//! Each element's radiosity is reconstructed linearly (its value plus a least-squares gradient from
//! its neighbours), evaluated and averaged at its corners within smoothing groups
//! ([`Model::corner_values`]), then interpolated across the element (Gouraud, perspective-correct). The
//! displayed quantity is radiance `L = B/π` (a Lambertian surface looks the same from every
//! direction), so a pixel here is directly comparable with a path tracer's. Each pixel is the
//! average over its square footprint, estimated from `s × s` samples (one per cell of a regular
//! grid, in an n-rooks arrangement, [`sample_offsets`]) — the same quantity as a box-filtered
//! path-traced pixel. Alpha is the fraction of the footprint covered; a sample that sees no
//! surface shows the sky's radiance in its direction when the scene has a sky (black otherwise), so
//! RGB is the footprint average of what the camera sees and alpha still says how much of it is
//! the scene.
//!
//! Single-sided faces seen from behind are culled, as glTF specifies for `doubleSided: false`.
//! The image is rendered in horizontal bands, in parallel, so memory stays bounded at any size.

pub mod shading;

use crate::color::Radiosity;
use crate::mesh::{Mesh, NO_ELEMENT};
use crate::model::Model;
use crate::raster::{self, Classify, ClipVertex, Plane, Polygon, ScreenVertex, Viewport};
use crate::scene::{Camera, Projection, Sky};
use glam::DVec3;
use rayon::prelude::*;

/// Default samples per pixel along each axis (4 × 4 = 16 per pixel).
pub const DEFAULT_SUPERSAMPLE: usize = 4;
/// Output rows per band.
const BAND_ROWS: usize = 8;
/// Radiance is clamped to this (W·m⁻²·sr⁻¹) before it becomes f32, so that interpolating and
/// summing up to 256 samples stays finite: far beyond anything real (the sun's disc is about 2e7),
/// but reachable by a huge emitter or a hemicube pixel's power landing on a minute element.
const MAX_RADIANCE: f64 = 1e30;

/// Image size and sampling.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RenderSettings {
    pub width: usize,
    pub height: usize,
    /// Samples per pixel along each axis.
    pub supersample: usize,
}

/// Linear RGBA: RGB is radiance in W·m⁻²·sr⁻¹, A is coverage in [0, 1]. Row 0 is the top.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearImage {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<[f32; 4]>,
}

impl LinearImage {
    pub fn pixel(&self, x: usize, y: usize) -> [f32; 4] {
        self.pixels[y * self.width + x]
    }
}

/// A projected triangle ready for scan conversion, with a radiance per vertex.
struct ScreenTri {
    v: [ScreenVertex; 3],
    color: [[f32; 3]; 3],
}

/// Sample positions inside a pixel for `s × s` supersampling: a regular grid's cells, each sample
/// shifted within its cell so that all `s²` samples have distinct x and distinct y offsets (the
/// "n-rooks" lattice of correlated multi-jittering, without the randomness). A straight edge along
/// either axis then splits the samples in steps of 1/s² of the pixel rather than 1/s, which is what
/// decides the error of pixels on the light's (nearly axis-aligned) edges.
pub fn sample_offsets(s: usize) -> Vec<(f32, f32)> {
    let n = s as f32;
    let mut out = Vec::with_capacity(s * s);
    for j in 0..s {
        for i in 0..s {
            out.push(((i as f32 + (j as f32 + 0.5) / n) / n, (j as f32 + (i as f32 + 0.5) / n) / n));
        }
    }
    out
}

/// Renders `radiosity` (one value per element, W/m²) on `model` as seen by `camera`: radiance
/// `L = B/π` per pixel, averaged over the pixel's footprint, with coverage in alpha.
pub fn render(model: &Model, radiosity: &[Radiosity], camera: &Camera, settings: &RenderSettings) -> LinearImage {
    let (w, h, s) = (settings.width, settings.height, settings.supersample.max(1));
    let radiance = vertex_radiance(model, radiosity);
    let view = View::new(camera, w as f64 / h as f64);
    let tris = project(&model.mesh, &view, &radiance, w, h);
    let bins = bin_by_band(&tris, h);
    let offsets = sample_offsets(s);
    let background = model.lights.sky.map(|sky| Background { sky, view: &view, width: w, height: h });
    let mut pixels = vec![[0.0f32; 4]; w * h];
    pixels.par_chunks_mut(BAND_ROWS * w).zip(bins.par_iter()).enumerate().for_each(|(band, (out, bin))| {
        let row0 = band * BAND_ROWS;
        rasterise_band(&tris, bin, &offsets, background.as_ref(), w, row0..(row0 + BAND_ROWS).min(h), out);
    });
    LinearImage { width: w, height: h, pixels }
}

/// Radiance at each smoothing group's vertex, W·m⁻²·sr⁻¹ as f32: the reconstructed corner
/// radiosity ([`Model::corner_values`]) over π, clamped to [`MAX_RADIANCE`].
fn vertex_radiance(model: &Model, radiosity: &[Radiosity]) -> Vec<[f32; 3]> {
    model.corner_values(radiosity).iter().map(|b| b.to_radiance().map(|c| c.min(MAX_RADIANCE)).0.to_f32()).collect()
}

/// Every visible element side clipped to the view and projected to the screen (pixel centres at
/// integer + 0.5), carrying the radiance of its corners. Single-sided faces seen from behind are
/// culled.
fn project(mesh: &Mesh, view: &View, radiance: &[[f32; 3]], w: usize, h: usize) -> Vec<ScreenTri> {
    let vp = Viewport {
        sx: w as f32 * 0.5,
        cx: w as f32 * 0.5,
        sy: -(h as f32) * 0.5,
        cy: h as f32 * 0.5,
        width: w,
        height: h,
        perspective: view.perspective,
    };
    let planes = [
        Plane { c: [-1.0, 0.0, 1.0, 0.0], k: 0.0 },
        Plane { c: [1.0, 0.0, 1.0, 0.0], k: 0.0 },
        Plane { c: [0.0, -1.0, 1.0, 0.0], k: 0.0 },
        Plane { c: [0.0, 1.0, 1.0, 0.0], k: 0.0 },
        Plane { c: [0.0, 0.0, 0.0, 1.0], k: -view.znear },
    ];
    let clip: Vec<[f32; 4]> = mesh.positions.iter().map(|p| view.to_clip(*p)).collect();
    let mut tris = Vec::new();
    for f in &mesh.faces {
        let e = if view.front_facing(f.normal, f.offset) { f.front } else { f.back };
        if e == NO_ELEMENT {
            continue;
        }
        let cv = [0, 1, 2].map(|k| {
            let mut bary = [0.0; 3];
            bary[k] = 1.0;
            ClipVertex { p: clip[f.v[k] as usize], bary }
        });
        let mut poly = Polygon::triangle(cv);
        match raster::classify(&cv, &planes) {
            Classify::Outside => continue,
            Classify::Inside => {}
            Classify::Straddles(mask) => raster::clip(&mut poly, &planes, mask),
        }
        let corners = [0, 1, 2].map(|k| radiance[mesh.corner_group[3 * e as usize + k] as usize]);
        raster::for_each_triangle(&poly, &vp, |st| {
            let color = st.map(|v| {
                let mut c = [0.0f32; 3];
                for (k, corner) in corners.iter().enumerate() {
                    for ch in 0..3 {
                        c[ch] += v.bary[k] * corner[ch];
                    }
                }
                c
            });
            tris.push(ScreenTri { v: *st, color });
        });
    }
    tris
}

/// The triangles that may touch each band of [`BAND_ROWS`] rows (a sample offset moves a vertex
/// by less than a pixel, hence the one-row margin).
fn bin_by_band(tris: &[ScreenTri], h: usize) -> Vec<Vec<u32>> {
    let bands = h.div_ceil(BAND_ROWS);
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); bands];
    for (i, t) in tris.iter().enumerate() {
        let y0 = t.v.iter().map(|v| v.y).fold(f32::INFINITY, f32::min).max(0.0) - 1.0;
        let y1 = t.v.iter().map(|v| v.y).fold(f32::NEG_INFINITY, f32::max).min(h as f32) + 1.0;
        // Off screen vertically (or NaN).
        if y0.partial_cmp(&y1).is_none_or(|o| o == std::cmp::Ordering::Greater) {
            continue;
        }
        let b0 = (y0.max(0.0) as usize / BAND_ROWS).min(bands - 1);
        let b1 = (y1.max(0.0) as usize / BAND_ROWS).min(bands - 1);
        for bin in &mut bins[b0..=b1] {
            bin.push(i as u32);
        }
    }
    bins
}

/// What a sample that sees no surface shows: the sky's radiance in the direction it looks.
struct Background<'a> {
    sky: Sky,
    view: &'a View,
    width: usize,
    height: usize,
}

impl Background<'_> {
    /// The radiance seen through raster point `(x, y)` (pixels from the top left), W·m⁻²·sr⁻¹.
    fn at(&self, x: f64, y: f64) -> [f32; 3] {
        let v = self.view;
        let dir = if v.perspective {
            let ndc_x = 2.0 * x / self.width as f64 - 1.0;
            let ndc_y = 1.0 - 2.0 * y / self.height as f64;
            (v.forward + v.right * (ndc_x / v.scale_x) + v.up * (ndc_y / v.scale_y)).normalize()
        } else {
            v.forward
        };
        self.sky.radiance_from(dir).map(|c| c.min(MAX_RADIANCE)).0.to_f32()
    }
}

/// Renders one band of rows into `out`: for each sample offset a z-buffered pass over the band's
/// triangles (perspective-correct colour), then the box-filter average of the samples (a sample
/// that sees nothing counts the `background`'s radiance, or none); alpha is the fraction of samples
/// covered.
fn rasterise_band(
    tris: &[ScreenTri],
    bin: &[u32],
    offsets: &[(f32, f32)],
    background: Option<&Background<'_>>,
    w: usize,
    rows: std::ops::Range<usize>,
    out: &mut [[f32; 4]],
) {
    let row0 = rows.start;
    let n = rows.len() * w;
    let mut depth = vec![f32::NEG_INFINITY; n];
    let mut color = vec![[0.0f32; 3]; n];
    let mut acc = vec![[0.0f32; 4]; n];
    for &(ox, oy) in offsets {
        depth.fill(f32::NEG_INFINITY);
        // The rasteriser samples at pixel centres: move the image so they land on (ox, oy).
        let (dx, dy) = (0.5 - ox, 0.5 - oy);
        for &ti in bin {
            let t = &tris[ti as usize];
            let v = t.v.map(|mut v| {
                v.x += dx;
                v.y += dy;
                v
            });
            raster::fill(&v, w, rows.clone(), |fr| {
                let i = (fr.y - row0) * w + fr.x;
                if fr.z > depth[i] {
                    depth[i] = fr.z;
                    // Perspective-correct weights: λ_k / w_k, renormalised.
                    let q = [fr.lambda[0] * v[0].inv_w, fr.lambda[1] * v[1].inv_w, fr.lambda[2] * v[2].inv_w];
                    let sum = q[0] + q[1] + q[2];
                    let mut c = [0.0f32; 3];
                    if sum > 0.0 {
                        for (qk, corner) in q.iter().zip(&t.color) {
                            for (ci, cc) in c.iter_mut().zip(corner) {
                                *ci += qk / sum * cc;
                            }
                        }
                    }
                    color[i] = c;
                }
            });
        }
        for (i, ((a, d), c)) in acc.iter_mut().zip(&depth).zip(&color).enumerate() {
            if *d > f32::NEG_INFINITY {
                a[0] += c[0];
                a[1] += c[1];
                a[2] += c[2];
                a[3] += 1.0;
            } else if let Some(bg) = background {
                let (x, y) = (i % w, row0 + i / w);
                let l = bg.at(x as f64 + f64::from(ox), y as f64 + f64::from(oy));
                a[0] += l[0];
                a[1] += l[1];
                a[2] += l[2];
            }
        }
    }
    let inv = 1.0 / offsets.len() as f32;
    for (o, a) in out.iter_mut().zip(&acc) {
        *o = a.map(|x| x * inv);
    }
}

/// A camera reduced to what projection needs.
struct View {
    eye: DVec3,
    right: DVec3,
    up: DVec3,
    forward: DVec3,
    /// Clip-space scale of view x and y.
    scale_x: f64,
    scale_y: f64,
    perspective: bool,
    znear: f32,
}

impl View {
    fn new(cam: &Camera, image_aspect: f64) -> Self {
        let forward = cam.forward.as_dvec3().normalize();
        let right = forward.cross(cam.up.as_dvec3()).normalize();
        let up = right.cross(forward);
        match cam.projection {
            Projection::Perspective { yfov, znear, .. } => {
                let t = (f64::from(yfov) * 0.5).tan();
                View {
                    eye: cam.eye.as_dvec3(),
                    right,
                    up,
                    forward,
                    scale_x: 1.0 / (t * image_aspect),
                    scale_y: 1.0 / t,
                    perspective: true,
                    znear: znear.max(1e-6),
                }
            }
            Projection::Orthographic { ymag, znear, .. } => View {
                eye: cam.eye.as_dvec3(),
                right,
                up,
                forward,
                scale_x: 1.0 / (f64::from(ymag) * image_aspect),
                scale_y: 1.0 / f64::from(ymag),
                perspective: false,
                znear,
            },
        }
    }

    fn to_clip(&self, p: DVec3) -> [f32; 4] {
        let d = p - self.eye;
        let (x, y, z) = (d.dot(self.right), d.dot(self.up), d.dot(self.forward));
        let w = if self.perspective { z } else { 1.0 };
        [(x * self.scale_x) as f32, (y * self.scale_y) as f32, w as f32, z as f32]
    }

    /// Whether the camera sees the front (counter-clockwise) side of a face with this plane.
    fn front_facing(&self, normal: DVec3, offset: f64) -> bool {
        if self.perspective {
            normal.dot(self.eye) - offset > 0.0
        } else {
            normal.dot(self.forward) < 0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::{Radiance, Rgb};
    use crate::mesh::{MeshSettings, Side};
    use crate::scene::{Material, Scene};
    use glam::Vec3;
    use std::f64::consts::PI;

    fn model(scene: &Scene, elements: usize) -> Model {
        Model::of(scene, &MeshSettings::new(elements))
    }

    fn square_scene(double_sided: bool) -> Scene {
        let mut s = Scene::new();
        let m = s.add_material(Material {
            source: None,
            reflectance: Rgb::splat(0.5),
            emission: Radiance(Rgb::ONE),
            double_sided,
            textures: Default::default(),
        });
        let p = vec![
            Vec3::new(-1.0, -1.0, 0.0),
            Vec3::new(1.0, -1.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(-1.0, 1.0, 0.0),
        ];
        s.add_surface("sq", m, p, vec![[0, 1, 2], [0, 2, 3]]).unwrap();
        s
    }

    fn camera(z: f32, fov_deg: f32) -> Camera {
        Camera {
            source: None,
            node: None,
            eye: Vec3::new(0.0, 0.0, z),
            forward: Vec3::new(0.0, 0.0, -z.signum()),
            up: Vec3::Y,
            projection: Projection::Perspective { yfov: fov_deg.to_radians(), aspect: None, znear: 0.01 },
        }
    }

    #[test]
    fn a_uniform_square_renders_its_radiance_without_cracks() {
        let m = model(&square_scene(false), 200);
        let b: Vec<Radiosity> = m.mesh.elements.iter().map(|_| Radiosity(Rgb::new(PI, 2.0 * PI, 0.5 * PI))).collect();
        // The square fills the view: every pixel must be covered and read L = B/π.
        let img = render(&m, &b, &camera(0.5, 60.0), &RenderSettings { width: 33, height: 17, supersample: 3 });
        for p in &img.pixels {
            assert!((p[3] - 1.0).abs() < 1e-6, "hole: {p:?}");
            assert!((p[0] - 1.0).abs() < 1e-5 && (p[1] - 2.0).abs() < 1e-5 && (p[2] - 0.5).abs() < 1e-5, "{p:?}");
        }
    }

    #[test]
    fn single_sided_backs_are_culled_and_double_sided_show_their_back() {
        let ss = RenderSettings { width: 8, height: 8, supersample: 2 };
        let one = model(&square_scene(false), 2);
        let b = vec![Radiosity(Rgb::splat(PI)); one.mesh.elements.len()];
        let img = render(&one, &b, &camera(-3.0, 20.0), &ss);
        assert!(img.pixels.iter().all(|p| p[3] == 0.0));

        let two = model(&square_scene(true), 4);
        let b: Vec<Radiosity> = two
            .mesh
            .elements
            .iter()
            .map(|e| Radiosity(if e.side == Side::Back { Rgb::splat(2.0 * PI) } else { Rgb::splat(PI) }))
            .collect();
        let back = render(&two, &b, &camera(-3.0, 20.0), &ss);
        let front = render(&two, &b, &camera(3.0, 20.0), &ss);
        assert!((back.pixel(4, 4)[0] - 2.0).abs() < 1e-5);
        assert!((front.pixel(4, 4)[0] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn partial_coverage_is_the_footprint_average() {
        // A square seen small in the middle: total coverage × pixel area = its projected area.
        let m = model(&square_scene(false), 2);
        let b = vec![Radiosity(Rgb::splat(PI)); m.mesh.elements.len()];
        let fov = 90.0f32;
        let img = render(&m, &b, &camera(4.0, fov), &RenderSettings { width: 64, height: 64, supersample: 8 });
        let covered: f32 = img.pixels.iter().map(|p| p[3]).sum();
        // Square half-width 1 at distance 4 with tan(45°) = 1: half-width 0.25 of the image half-width.
        let expected = (64.0 * 0.25) * (64.0 * 0.25);
        assert!((covered - expected).abs() < 0.01 * expected, "{covered} vs {expected}");
    }
}
