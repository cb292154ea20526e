//! Meshing: scene surfaces → elements, the unit the solver stores radiosity for.
//!
//! The input triangles are welded by exact position across the whole scene, cleaned (zero-area and
//! non-finite triangles dropped and counted), then refined by conforming longest-edge bisection
//! ([`refine`]) until no edge is longer than a target length `h` chosen so that the element count
//! meets the budget. Bisection at shared midpoints keeps the mesh free of T-vertices (no cracks), and
//! the same routine is what adaptive refinement builds on.
//!
//! A geometric triangle is a [`Face`]; each side that radiates is an [`Element`] (one for a single-sided
//! material, two for a double-sided one, so the two sides of a thin wall keep separate radiosities).
//! Element radiosity is per RGB channel. For display, element values are averaged to vertices only
//! within a smoothing group (same surface and side, normals within [`CREASE_ANGLE_DEG`], and the
//! file's own normals agreeing), so light never bleeds across creases or between materials.

pub mod contact;
pub mod cover;
pub mod refine;
pub mod shadow;

use crate::cancel::{Interrupt, Interrupted};
use crate::color::{Radiosity, Rgb};
use crate::scene::texture::Texture;
use crate::scene::{Material, Scene, SurfaceSource, MAX_COORDINATE};
use glam::{DVec3, Vec3};
use refine::{RefineStats, Tri};
use shadow::{Caster, Discontinuity};
use std::collections::HashMap;

/// Element corners are averaged into one display vertex only if their faces meet at less than this
/// angle: 45° keeps tessellated curved surfaces smooth and box corners sharp.
pub const CREASE_ANGLE_DEG: f64 = 45.0;

/// Normals the file gives at a shared vertex must agree to within this angle for the corners to be
/// smoothed together: authors split normals exactly where they want a hard edge.
const AUTHORED_NORMAL_ANGLE_DEG: f64 = 1.0;

/// A triangle is degenerate when its area is below this fraction of its longest edge squared, i.e.
/// its smallest height is below ~2e-12 of its length: collinear to rounding, its normal undefined.
/// (Relative to the triangle itself, so one far-off vertex elsewhere cannot condemn the scene.)
const DEGENERATE_SHAPE: f64 = 1e-12;

/// Element id sentinel: a face side that does not radiate (back of a single-sided surface).
pub const NO_ELEMENT: u32 = u32::MAX;

/// An element's index in [`Mesh::elements`] (and in every per-element array of a solve).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ElementId(pub u32);

impl ElementId {
    #[inline]
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// A shooting patch's index in [`Mesh::patches`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct PatchId(pub u32);

impl PatchId {
    #[inline]
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// Which side of a face an element is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Side {
    /// The counter-clockwise side (glTF front face).
    Front,
    Back,
}

/// A geometric triangle of the refined mesh.
#[derive(Clone, Copy, Debug)]
pub struct Face {
    /// Welded vertex indices, counter-clockwise seen from the front.
    pub v: [u32; 3],
    /// Element of the front side.
    pub front: u32,
    /// Element of the back side, or [`NO_ELEMENT`] when the material is single-sided.
    pub back: u32,
    pub surface: u32,
    /// Unit normal of the front side.
    pub normal: DVec3,
    /// Plane offset: points `p` on the face satisfy `normal · p = offset`.
    pub offset: f64,
}

/// One radiating side of a face: the solver's unknown.
#[derive(Clone, Copy, Debug)]
pub struct Element {
    pub face: u32,
    pub side: Side,
    pub surface: u32,
    /// Centroid, metres.
    pub centroid: DVec3,
    /// Unit normal pointing out of the radiating side.
    pub normal: DVec3,
    /// Area, m².
    pub area: f64,
    /// Diffuse reflectance ρ per channel.
    pub reflectance: Rgb,
    /// Emitted radiosity `E = π L_e`, W/m² per channel.
    pub emission: Radiosity,
    /// The shooting patch this element belongs to.
    pub patch: PatchId,
}

/// A group of coplanar elements of one surface side that shoots as one (substructuring, Cohen,
/// Greenberg, Immel & Brock 1986): one hemicube at its centroid distributes its unshot power to the
/// elements, which receive individually. Emitters are grouped like every other surface, so the
/// shot count follows the patch count, unless a group would carry more than [`STRONG_EMITTER`] of
/// the emitted power: its elements then shoot alone, so strong direct light and its penumbrae keep
/// the element resolution.
#[derive(Clone, Copy, Debug)]
pub struct Patch {
    /// Area-weighted centroid, metres.
    pub centroid: DVec3,
    /// Unit normal of the radiating side.
    pub normal: DVec3,
    /// Σ element areas, m².
    pub area: f64,
    /// Its elements are `patch_elements[first..first + count]`.
    pub first: u32,
    pub count: u32,
}

/// A scene surface as the mesh keeps it, for reports.
#[derive(Clone, Debug)]
pub struct SurfaceInfo {
    pub source: SurfaceSource,
    pub material: usize,
    /// Geometric area after cleaning, m² (one side).
    pub area: f64,
    /// Whether the surface has texture coordinate sets 0 and 1.
    pub has_uv: [bool; 2],
}

/// Counts from meshing.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MeshStats {
    pub input_triangles: usize,
    pub degenerate_dropped: usize,
    pub non_finite_dropped: usize,
    /// Target edge length of the uniform refinement, metres (infinite if nothing was refined).
    pub target_edge: f64,
    pub refine: RefineStats,
    /// Input triangles cut where surfaces meet ([`contact`]).
    pub contact: contact::ContactStats,
}

/// The refined mesh the solver works on: geometry, the radiating sides as elements, shooting
/// patches and smoothing groups. What shooting needs besides (the BVH, the hemicube's draw list,
/// burial) is built from it by [`crate::accel`].
#[derive(Clone, Debug)]
pub struct Mesh {
    /// Welded vertex positions, metres.
    pub positions: Vec<DVec3>,
    pub faces: Vec<Face>,
    pub elements: Vec<Element>,
    pub surfaces: Vec<SurfaceInfo>,
    pub materials: Vec<Material>,
    /// Smoothing group of corner `k` of element `e` at `3 * e + k` (corner `k` is vertex
    /// `faces[e.face].v[k]`).
    pub corner_group: Vec<u32>,
    pub group_count: usize,
    pub patches: Vec<Patch>,
    /// Element ids grouped by patch.
    pub patch_elements: Vec<u32>,
    /// Length of the scene's bounding-box diagonal, metres.
    pub extent: f64,
    pub stats: MeshStats,
    pub warnings: Vec<String>,
    /// The hard shadow lines and cover outlines the input was cut along, kept so that further
    /// refinement smooths within their sides too.
    discontinuities: Vec<Discontinuity>,
    /// If the input was cut along its covers' outlines: how far in front of an element (metres)
    /// the back of a one-sided face buries it ([`cover::COVER_GAP`] of the extent).
    cover_gap: Option<f64>,
    /// The refinement triangles behind `faces` (same order), kept for further refinement.
    tris: Vec<Tri>,
    /// The scene's textures, for element reflectance and emission (shared, not copied).
    textures: std::sync::Arc<Vec<Texture>>,
}

/// How to mesh.
#[derive(Clone, Copy, Debug)]
pub struct MeshSettings {
    /// Most elements to make (both sides of double-sided faces count). The input triangles are never
    /// merged, so a scene with more of them than this keeps them all (with a warning).
    pub max_elements: usize,
    /// Elements per shooting patch (1: every element shoots; 4: patches twice the element size).
    pub elements_per_patch: usize,
    /// Cut the input where surfaces meet before refining ([`contact`]), so no element straddles
    /// a contact line and light does not crawl under the blocks of the Cornell box (the README's
    /// benchmark gives the error with and without).
    pub contacts: bool,
    /// Cut the input along the hard shadows of suns and point lights too, and smooth the display
    /// only within each side of them ([`shadow`]). Needs `contacts`.
    pub shadows: bool,
    /// Cut the input along the outlines of covers (a light panel just below the ceiling) too, bury
    /// what they cover and smooth the display within each side ([`cover`]). Needs `contacts`.
    pub covers: bool,
    /// Cut the input along the shadows that the corners of strong emitting triangles throw too
    /// (the bounds of their penumbrae, [`shadow::Caster::Corner`]; smoothing goes across them).
    /// Needs `contacts` and `shadows` (meshing version 4 and later).
    pub penumbrae: bool,
    /// Clip cut segments strictly and give up on a region's shadow lines, not the scene's, where
    /// they cannot be triangulated ([`contact::CutRules::robust`]; meshing version 5 and later).
    pub robust_cuts: bool,
    /// How the search for the element budget's edge length narrows ([`refine::Narrowing`]).
    pub narrowing: refine::Narrowing,
}

/// An emitting input triangle casts penumbra lines from its corners if it emits at least this
/// fraction of the power all input triangles emit: the Cornell light's two triangles hold half
/// each, while a tessellated glowing object spreads its power over many weak triangles whose
/// lines would only cost elements.
pub const PENUMBRA_EMITTER: f64 = 0.05;

/// At most this many corners cast penumbra lines (the strongest triangles' first): each is a point
/// caster of its own, with the cost of one point light.
pub const MAX_PENUMBRA_CORNERS: usize = 16;

/// A group of elements that would shoot more than this fraction of the scene's emitted power
/// shoots element by element instead. Such a shot carries the direct light that decides the
/// picture, and one eye for the group turns its penumbrae into the hard shadows of a few point
/// lights (on the Cornell box, grouping the light's elements visibly raised the image error
/// against the path tracer). Weak emitters keep the grouping and its many fewer shots. The solver
/// renders shots above
/// the same fraction at twice the hemicube resolution
/// ([`crate::solver::DEFAULT_STRONG_SHOT`]).
pub const STRONG_EMITTER: f64 = 5e-3;

/// Default elements per shooting patch: 16 (patch edges four times the element edges). Shooting
/// from patches instead of elements takes an order of magnitude fewer shots to the same unshot
/// fraction, for a modest loss of image error against a path tracer (the README's benchmark).
pub const DEFAULT_ELEMENTS_PER_PATCH: usize = 16;

impl MeshSettings {
    pub fn new(max_elements: usize) -> Self {
        MeshSettings {
            max_elements,
            elements_per_patch: DEFAULT_ELEMENTS_PER_PATCH,
            contacts: true,
            shadows: true,
            covers: true,
            penumbrae: false,
            robust_cuts: false,
            narrowing: refine::Narrowing::MostElements,
        }
    }
}

impl Mesh {
    /// The elements of patch `p`, in element order.
    pub fn patch_members(&self, p: PatchId) -> &[u32] {
        let patch = &self.patches[p.index()];
        &self.patch_elements[patch.first as usize..(patch.first + patch.count) as usize]
    }

    /// The bisection trees behind `faces` (same order): what further refinement and the hemicube's
    /// draw list ([`crate::accel::DrawList`]) are built from.
    pub fn refinement(&self) -> &[Tri] {
        &self.tris
    }

    /// The corners of element `e`'s face, wound so that their normal is the element's (the back
    /// side's the other way round).
    pub fn polygon(&self, e: &Element) -> [DVec3; 3] {
        let p = self.faces[e.face as usize].v.map(|i| self.positions[i as usize]);
        if e.side == Side::Back {
            [p[0], p[2], p[1]]
        } else {
            p
        }
    }

    /// Builds the mesh of a scene to the element budget.
    pub fn build(scene: &Scene, settings: &MeshSettings) -> Mesh {
        match Mesh::build_until(scene, settings, &crate::cancel::never) {
            Ok(m) => m,
            Err(Interrupted) => unreachable!("an interrupt check that never fires interrupted"),
        }
    }

    /// [`Mesh::build`], stopping once `interrupted` says so (polled between the stages, every few
    /// thousand triangles while welding, and before each trial refinement).
    pub fn build_until(
        scene: &Scene,
        settings: &MeshSettings,
        interrupted: Interrupt<'_>,
    ) -> Result<Mesh, Interrupted> {
        let mut warnings = Vec::new();
        let (positions, tris, mut stats, surfaces) = weld(scene, interrupted)?;
        let extent = {
            let mut b = crate::scene::Bounds::empty();
            positions.iter().for_each(|&p| b.grow(p));
            b.diagonal()
        };
        if stats.degenerate_dropped + stats.non_finite_dropped > 0 {
            warnings.push(format!(
                "dropped {} zero-area and {} non-finite or out-of-range triangle(s)",
                stats.degenerate_dropped, stats.non_finite_dropped
            ));
        }
        let sides: Vec<u32> = scene.materials.iter().map(|m| if m.double_sided { 2 } else { 1 }).collect();
        let side_count = |t: &Tri| sides[surfaces[t.surface as usize].material] as usize;
        let base: usize = tris.iter().map(side_count).sum();

        let mut lines = Vec::new();
        let mut cover_gap = None;
        let (positions, tris, h, refine_stats) = if base >= settings.max_elements {
            if base > settings.max_elements {
                warnings.push(format!(
                    "the scene has {base} element(s) before refinement, more than the budget of {}; none are split",
                    settings.max_elements
                ));
            }
            let mut tris = tris;
            // Every input triangle stays a receiver, but the scene shoots from about as many
            // patches as the budget makes (budget / patch_elements): each shot draws every element,
            // so shots must follow the budget, not the input.
            let per_patch = if settings.elements_per_patch <= 1 {
                1
            } else {
                let patches = (settings.max_elements / settings.elements_per_patch).max(1);
                base.div_ceil(patches).max(settings.elements_per_patch)
            };
            cluster_tags(&mut tris, &positions, per_patch);
            (positions, tris, f64::INFINITY, RefineStats::default())
        } else {
            if interrupted() {
                return Err(Interrupted);
            }
            // Element edges on every contact line and hard shadow line first, unless that alone
            // would fill the budget; then contact lines only.
            let mut casters = if settings.shadows { casters(scene) } else { Vec::new() };
            let hard_casters = casters.len();
            if settings.shadows && settings.penumbrae {
                casters.extend(penumbra_corners(scene, &positions, &tris, &surfaces));
            }
            let rules = contact::CutRules { covers: settings.covers, robust: settings.robust_cuts };
            let attempts: Vec<&[Caster]> = if casters.is_empty() { vec![&[]] } else { vec![&casters, &[]] };
            let mut cut = None;
            let mut shadows_dropped = false;
            for casters in attempts.into_iter().filter(|_| settings.contacts) {
                let mut p = positions.clone();
                // The triangulation crate asserts its own invariants; should one fail on some
                // degenerate input, that input is meshed uncut rather than failing.
                let done = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    contact::conform(&mut p, &tris, extent, settings.max_elements, casters, rules, &|t| {
                        side_count(t) == 2
                    })
                }))
                .ok()
                .flatten();
                if let Some((t, c, l)) = done {
                    if t.iter().map(side_count).sum::<usize>() < settings.max_elements {
                        cut = Some((p, t, c, l));
                        break;
                    }
                }
                shadows_dropped |= !casters.is_empty();
            }
            let (positions, tris) = match cut {
                Some((p, t, c, l)) => {
                    stats.contact = c;
                    lines = l;
                    if settings.covers && !c.covers_skipped {
                        cover_gap = Some(cover::COVER_GAP * extent);
                    }
                    (p, t)
                }
                None => (positions, tris),
            };
            if shadows_dropped || stats.contact.shadows_skipped > 0 {
                let skipped = if shadows_dropped { casters.len() } else { stats.contact.shadows_skipped };
                warnings.push(format!(
                    "the shadows of {skipped} of the scene's {} shadow caster(s) ({hard_casters} sun(s) and point \
                     light(s), {} area-light corner(s)) are not meshed to (their lines would take more elements or \
                     time than the budget allows): their edges are only as sharp as the elements there",
                    casters.len(),
                    casters.len() - hard_casters
                ));
            }
            // Each bisection halves an area: k elements per patch means patch edges √k times longer.
            let scale = (settings.elements_per_patch.max(1) as f64).sqrt();
            refine::to_budget(
                positions,
                tris,
                settings.max_elements,
                scale,
                &|t| side_count(t),
                settings.narrowing,
                interrupted,
            )?
        };
        if interrupted() {
            return Err(Interrupted);
        }
        stats.target_edge = h;
        stats.refine = refine_stats;
        let textures = std::sync::Arc::new(scene.textures.clone());
        Ok(assemble(&scene.materials, textures, positions, tris, surfaces, (lines, cover_gap), stats, extent, warnings))
    }

    /// A copy with every face that holds a marked element (one flag per element) bisected once,
    /// plus whatever splits conformity then requires — no T-vertices. Elements keep their surface
    /// and shooting patch.
    /// Shooting patches that grow past `patch_cap` elements per side are split
    /// ([`refine::cap_tags`]).
    pub fn refined(&self, marked: &[bool], patch_cap: usize) -> Mesh {
        let mut tris = self.tris.clone();
        for (e, el) in self.elements.iter().enumerate() {
            if marked.get(e).copied().unwrap_or(false) {
                tris[el.face as usize].split = 1;
            }
        }
        let mut positions = self.positions.clone();
        let (mut tris, passes) = refine::refine(&mut positions, &tris, &|t, _| t.split > 0, usize::MAX)
            .unwrap_or_else(|| (self.tris.clone(), 0));
        refine::cap_tags(&mut tris, patch_cap);
        let mut stats = self.stats.clone();
        stats.refine.closure_passes = passes;
        assemble(
            &self.materials,
            self.textures.clone(),
            positions,
            tris,
            self.surfaces.clone(),
            (self.discontinuities.clone(), self.cover_gap),
            stats,
            self.extent,
            self.warnings.clone(),
        )
    }

    /// The hard shadow lines ([`shadow`]) and cover outlines ([`cover`]) the input was cut along.
    pub fn discontinuities(&self) -> &[Discontinuity] {
        &self.discontinuities
    }

    /// How far in front of an element the back of a parallel one-sided face buries it, metres, if
    /// the input was cut along its covers' outlines ([`cover`]).
    pub fn cover_gap(&self) -> Option<f64> {
        self.cover_gap
    }

    /// The scene's textures, which [`Material::textures`] index.
    pub fn textures(&self) -> &[Texture] {
        &self.textures
    }

    /// Total area of all elements (both sides of double-sided faces), m².
    pub fn element_area(&self) -> f64 {
        self.elements.iter().map(|e| e.area).sum()
    }

    /// Element of `face` on the side that faces point `p`, or [`NO_ELEMENT`].
    pub fn element_facing(&self, face: &Face, p: DVec3) -> u32 {
        if face.normal.dot(p) - face.offset > 0.0 {
            face.front
        } else {
            face.back
        }
    }
}

/// What [`weld`] makes: welded positions, triangles, counts and the surfaces as the mesh keeps them.
type Welded = (Vec<DVec3>, Vec<Tri>, MeshStats, Vec<SurfaceInfo>);

/// Welds vertices by exact position across the scene and drops triangles that cannot radiate.
fn weld(scene: &Scene, interrupted: Interrupt<'_>) -> Result<Welded, Interrupted> {
    let mut stats = MeshStats::default();
    let mut index: HashMap<[u32; 3], u32> = HashMap::new();
    let mut positions: Vec<DVec3> = Vec::new();
    let mut tris = Vec::new();
    let mut surfaces = Vec::with_capacity(scene.surfaces.len());
    for (si, s) in scene.surfaces.iter().enumerate() {
        let mut area = 0.0;
        stats.input_triangles += s.triangles.len();
        for (k, t) in s.triangles.iter().enumerate() {
            if crate::cancel::due(k, interrupted) {
                return Err(Interrupted);
            }
            let p = t.map(|i| s.positions[i as usize]);
            if p.iter().any(|v| !v.is_finite() || v.abs().max_element() > MAX_COORDINATE) {
                stats.non_finite_dropped += 1;
                continue;
            }
            let pd = p.map(Vec3::as_dvec3);
            let cross = (pd[1] - pd[0]).cross(pd[2] - pd[0]);
            let a = 0.5 * cross.length();
            let longest2 =
                pd[0].distance_squared(pd[1]).max(pd[1].distance_squared(pd[2])).max(pd[2].distance_squared(pd[0]));
            // NaN fails the comparison too.
            let well_shaped = a > DEGENERATE_SHAPE * longest2;
            if !well_shaped || !cross.normalize_or_zero().is_normalized() {
                stats.degenerate_dropped += 1;
                continue;
            }
            let v = p.map(|q| {
                // +0.0 folds -0.0 into 0.0 so equal positions weld.
                let key = [(q.x + 0.0).to_bits(), (q.y + 0.0).to_bits(), (q.z + 0.0).to_bits()];
                *index.entry(key).or_insert_with(|| {
                    positions.push(q.as_dvec3());
                    (positions.len() - 1) as u32
                })
            });
            if v[0] == v[1] || v[1] == v[2] || v[0] == v[2] {
                stats.degenerate_dropped += 1;
                continue;
            }
            let normals = match &s.normals {
                Some(n) => t.map(|i| n[i as usize]),
                None => [Vec3::ZERO; 3],
            };
            area += a;
            let uv = [0, 1].map(|k| match &s.uvs[k] {
                Some(u) => t.map(|i| u[i as usize]),
                None => [glam::Vec2::ZERO; 3],
            });
            tris.push(Tri::new(v, normals, si as u32, uv));
        }
        surfaces.push(SurfaceInfo {
            source: s.source.clone(),
            material: s.material,
            area,
            has_uv: [s.uvs[0].is_some(), s.uvs[1].is_some()],
        });
    }
    Ok((positions, tris, stats, surfaces))
}

#[allow(clippy::too_many_arguments)]
fn assemble(
    materials: &[Material],
    textures: std::sync::Arc<Vec<Texture>>,
    positions: Vec<DVec3>,
    tris: Vec<Tri>,
    surfaces: Vec<SurfaceInfo>,
    (discontinuities, cover_gap): (Vec<Discontinuity>, Option<f64>),
    stats: MeshStats,
    extent: f64,
    warnings: Vec<String>,
) -> Mesh {
    let mut faces = Vec::with_capacity(tris.len());
    let mut elements = Vec::with_capacity(tris.len());
    for (fi, t) in tris.iter().enumerate() {
        let p = t.v.map(|i| positions[i as usize]);
        let cross = (p[1] - p[0]).cross(p[2] - p[0]);
        let area = 0.5 * cross.length();
        let normal = cross.normalize();
        let centroid = (p[0] + p[1] + p[2]) / 3.0;
        let info = &surfaces[t.surface as usize];
        let material = &materials[info.material];
        // Texture means over the element's texture-space triangle, in linear space.
        let textured = |r: Option<crate::scene::texture::TextureRef>| {
            r.filter(|r| info.has_uv[r.texcoord as usize]).and_then(|r| {
                textures.get(r.texture).map(|tex| Rgb::from_f32(tex.triangle_mean(&r, t.uv[r.texcoord as usize])))
            })
        };
        let reflectance = match textured(material.textures.base_color) {
            Some(m) => (material.reflectance * m).clamp(0.0, crate::scene::MAX_REFLECTANCE),
            None => material.reflectance,
        };
        let emission = match textured(material.textures.emissive) {
            Some(m) => Radiosity(material.emission.to_radiosity().0 * m),
            None => material.emission.to_radiosity(),
        };
        let mut make = |side: Side, normal: DVec3| {
            elements.push(Element {
                face: fi as u32,
                side,
                surface: t.surface,
                centroid,
                normal,
                area,
                reflectance,
                emission,
                patch: PatchId(0),
            });
            (elements.len() - 1) as u32
        };
        let front = make(Side::Front, normal);
        let back = if material.double_sided { make(Side::Back, -normal) } else { NO_ELEMENT };
        faces.push(Face { v: t.v, front, back, surface: t.surface, normal, offset: normal.dot(p[0]) });
    }
    let lines = shadow::LineIndex::new(&discontinuities, extent);
    let (corner_group, group_count) = smoothing_groups(&positions, &faces, &elements, &tris, &lines);
    let (patches, patch_elements) = make_patches(&mut elements, &tris);
    Mesh {
        positions,
        faces,
        elements,
        surfaces,
        materials: materials.to_vec(),
        corner_group,
        group_count,
        patches,
        patch_elements,
        extent,
        stats,
        warnings,
        discontinuities,
        cover_gap,
        tris,
        textures,
    }
}

/// The scene's sources of hard shadows: its suns and point lights (spot lights as points: their
/// cones' edges are soft).
fn casters(scene: &Scene) -> Vec<Caster> {
    let suns = scene.lights.suns.iter().map(|s| Caster::Direction(s.direction));
    let points = scene.lights.points.iter().map(|p| Caster::Point(p.position.as_dvec3()));
    suns.chain(points)
        .filter(|c| match c {
            Caster::Direction(d) => d.is_normalized(),
            Caster::Point(p) => p.is_finite(),
            Caster::Corner(p, n) => p.is_finite() && n.is_normalized(),
        })
        .collect()
}

/// The corners of the scene's strong emitting triangles ([`PENUMBRA_EMITTER`], at most
/// [`MAX_PENUMBRA_CORNERS`], strongest first), each with its triangle's normal.
fn penumbra_corners(scene: &Scene, positions: &[DVec3], tris: &[Tri], surfaces: &[SurfaceInfo]) -> Vec<Caster> {
    let power = |t: &Tri| {
        let p = t.v.map(|i| positions[i as usize]);
        let area = 0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length();
        scene.materials[surfaces[t.surface as usize].material].emission.0.sum() * area
    };
    let mut emitting: Vec<(f64, &Tri)> = tris.iter().map(|t| (power(t), t)).filter(|e| e.0 > 0.0).collect();
    let total: f64 = emitting.iter().map(|e| e.0).sum();
    emitting.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut corners: Vec<Caster> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (_, t) in emitting.into_iter().take_while(|e| e.0 >= PENUMBRA_EMITTER * total) {
        let p = t.v.map(|i| positions[i as usize]);
        let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
        if n == DVec3::ZERO {
            continue;
        }
        for (k, &v) in t.v.iter().enumerate() {
            if corners.len() < MAX_PENUMBRA_CORNERS && seen.insert(v) {
                corners.push(Caster::Corner(p[k], n));
            }
        }
    }
    corners
}

/// Shooting patches for a mesh that is not refined (more input triangles than the budget): nearby
/// triangles of one surface that face the same principal direction, grouped in a grid whose cells
/// hold about `per_patch` of them, so shots scale with the patch count even for million-triangle
/// inputs. Such patches are curved where the input is (a sphere's sixth): a shot looks from one of
/// its elements (the solver's eye), which is the point-source approximation substructuring makes
/// anyway, and the hybrid rows leave their near field to the hemicube
/// ([`crate::formfactor::hybrid::NEAR_FIELD_MEMBERS`]).
fn cluster_tags(tris: &mut [Tri], positions: &[DVec3], per_patch: usize) {
    if per_patch <= 1 || tris.is_empty() {
        for (i, t) in tris.iter_mut().enumerate() {
            t.tag = i as u32;
        }
        return;
    }
    let area_of = |t: &Tri| {
        let p = t.v.map(|i| positions[i as usize]);
        ((p[1] - p[0]).cross(p[2] - p[0]).length() * 0.5, (p[0] + p[1] + p[2]) / 3.0, (p[1] - p[0]).cross(p[2] - p[0]))
    };
    let total: f64 = tris.iter().map(|t| area_of(t).0).sum();
    // Cell edge so a cell of a flat surface holds about `per_patch` average triangles.
    let cell = (total / tris.len() as f64 * per_patch as f64).sqrt().max(1e-12);
    let mut ids: HashMap<(u32, i64, i64, i64, u8), u32> = HashMap::new();
    for t in tris.iter_mut() {
        let (_, c, n) = area_of(t);
        let a = n.abs();
        let axis = if a.x >= a.y && a.x >= a.z {
            0
        } else if a.y >= a.z {
            1
        } else {
            2
        };
        let dir = axis * 2 + u8::from(n[axis as usize] < 0.0);
        let key =
            (t.surface, (c.x / cell).floor() as i64, (c.y / cell).floor() as i64, (c.z / cell).floor() as i64, dir);
        let next = ids.len() as u32;
        t.tag = *ids.entry(key).or_insert(next);
    }
}

/// Groups elements into shooting patches by refinement tag and side, except that the elements of
/// a group emitting more than [`STRONG_EMITTER`] of the scene's emitted power are patches of their
/// own.
fn make_patches(elements: &mut [Element], tris: &[Tri]) -> (Vec<Patch>, Vec<u32>) {
    let key = |el: &Element| (tris[el.face as usize].tag, el.side);
    let mut emitted: HashMap<(u32, Side), f64> = HashMap::new();
    let mut total = 0.0;
    for el in elements.iter() {
        let power = el.emission.over_area(el.area).sum();
        if power > 0.0 {
            *emitted.entry(key(el)).or_default() += power;
            total += power;
        }
    }
    let mut index: HashMap<(u32, Side), u32> = HashMap::new();
    let mut members: Vec<Vec<u32>> = Vec::new();
    for (e, el) in elements.iter_mut().enumerate() {
        let strong = emitted.get(&key(el)).is_some_and(|&p| p > STRONG_EMITTER * total);
        let p = if strong {
            members.push(Vec::new());
            (members.len() - 1) as u32
        } else {
            *index.entry(key(el)).or_insert_with(|| {
                members.push(Vec::new());
                (members.len() - 1) as u32
            })
        };
        el.patch = PatchId(p);
        members[p as usize].push(e as u32);
    }
    let mut patches = Vec::with_capacity(members.len());
    let mut flat = Vec::with_capacity(elements.len());
    for m in &members {
        let area: f64 = m.iter().map(|&e| elements[e as usize].area).sum();
        let centroid =
            m.iter().map(|&e| elements[e as usize].centroid * elements[e as usize].area).sum::<DVec3>() / area;
        let normal = m.iter().map(|&e| elements[e as usize].normal * elements[e as usize].area).sum::<DVec3>();
        let normal = normal.try_normalize().unwrap_or(elements[m[0] as usize].normal);
        patches.push(Patch { centroid, normal, area, first: flat.len() as u32, count: m.len() as u32 });
        flat.extend_from_slice(m);
    }
    (patches, flat)
}

/// Assigns each element corner a smoothing group (see the module docs). Greedy clustering against
/// group leaders keeps it linear in the vertex valence.
fn smoothing_groups(
    positions: &[DVec3],
    faces: &[Face],
    elements: &[Element],
    tris: &[Tri],
    lines: &shadow::LineIndex<'_>,
) -> (Vec<u32>, usize) {
    let cos_crease = CREASE_ANGLE_DEG.to_radians().cos();
    let cos_authored = AUTHORED_NORMAL_ANGLE_DEG.to_radians().cos() as f32;
    // Corners incident to each vertex (CSR).
    let mut start = vec![0u32; positions.len() + 1];
    for f in faces {
        for &v in &f.v {
            start[v as usize + 1] += 1;
        }
    }
    for i in 0..positions.len() {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut incident = vec![(0u32, 0u8); start[positions.len()] as usize];
    for (fi, f) in faces.iter().enumerate() {
        for (k, &v) in f.v.iter().enumerate() {
            incident[fill[v as usize] as usize] = (fi as u32, k as u8);
            fill[v as usize] += 1;
        }
    }
    let mut group = vec![u32::MAX; 3 * elements.len()];
    let mut count = 0u32;
    // (surface, side, leader normal, leader authored normal, side of the shadow lines, group)
    let mut leaders: Vec<(u32, Side, DVec3, Vec3, u32, u32)> = Vec::new();
    for v in 0..positions.len() {
        leaders.clear();
        for &(fi, k) in &incident[start[v] as usize..start[v + 1] as usize] {
            let f = &faces[fi as usize];
            let authored = tris[fi as usize].n[k as usize];
            for (e, sign) in [(f.front, 1.0), (f.back, -1.0)] {
                if e == NO_ELEMENT {
                    continue;
                }
                let el = &elements[e as usize];
                let authored = authored * sign as f32;
                let mask = lines.side_mask(positions[v], el.centroid, el.normal);
                let found = leaders.iter().find(|(s, side, n, a, m, _)| {
                    *s == el.surface
                        && *side == el.side
                        && *m == mask
                        && n.dot(el.normal) >= cos_crease
                        && (a.dot(authored) >= cos_authored || (*a == Vec3::ZERO && authored == Vec3::ZERO))
                });
                let g = match found {
                    Some(l) => l.5,
                    None => {
                        leaders.push((el.surface, el.side, el.normal, authored, mask, count));
                        count += 1;
                        count - 1
                    }
                };
                group[3 * e as usize + k as usize] = g;
            }
        }
    }
    (group, count as usize)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::color::Radiance;
    use crate::scene::{default_scene as cornell, Material};

    pub(crate) fn quad_scene(double_sided: bool) -> Scene {
        let mut s = Scene::new();
        let m = s.add_material(Material {
            source: None,
            reflectance: Rgb::splat(0.5),
            emission: Radiance::default(),
            double_sided,
            textures: Default::default(),
        });
        let p = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        s.add_surface("quad", m, p, vec![[0, 1, 2], [0, 2, 3]]).unwrap();
        s
    }

    /// A scene of more triangles than the budget keeps every one as an element but shoots from
    /// about as many patches as the budget would make (budget / patch_elements), each of one side
    /// and facing one way.
    #[test]
    fn an_input_over_the_budget_shoots_from_the_budget_s_patch_count() {
        let mut s = Scene::new();
        let m = s.add_material(Material {
            source: None,
            reflectance: Rgb::splat(0.5),
            emission: Radiance::default(),
            double_sided: false,
            textures: Default::default(),
        });
        let n = 100;
        let p: Vec<Vec3> = (0..=n)
            .flat_map(|i| (0..=n).map(move |j| Vec3::new(i as f32 / n as f32, 0.0, j as f32 / n as f32)))
            .collect();
        let at = |i: u32, j: u32| i * (n + 1) + j;
        let t: Vec<[u32; 3]> = (0..n)
            .flat_map(|i| {
                (0..n).flat_map(move |j| {
                    [[at(i, j), at(i, j + 1), at(i + 1, j)], [at(i + 1, j), at(i, j + 1), at(i + 1, j + 1)]]
                })
            })
            .collect();
        s.add_surface("grid", m, p, t).unwrap();
        let mesh = Mesh::build(&s, &MeshSettings::new(2000));
        assert_eq!(mesh.elements.len(), 2 * (n * n) as usize, "every input triangle is an element");
        let want = 2000 / DEFAULT_ELEMENTS_PER_PATCH;
        assert!(
            (want / 2..=want * 2).contains(&mesh.patches.len()),
            "{} patches for a budget of {want}",
            mesh.patches.len()
        );
        let members: usize = mesh.patches.iter().map(|p| p.count as usize).sum();
        assert_eq!(members, mesh.elements.len());
    }

    #[test]
    fn budget_is_met_and_area_kept() {
        let s = quad_scene(false);
        for budget in [2, 10, 100, 1000, 5000] {
            let m = Mesh::build(&s, &MeshSettings::new(budget));
            assert!(m.elements.len() <= budget.max(2), "{} > {budget}", m.elements.len());
            assert!(m.elements.len() * 3 >= budget.min(1000), "budget {budget} gave only {}", m.elements.len());
            assert!((m.element_area() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn double_sided_faces_get_two_elements() {
        let m = Mesh::build(&quad_scene(true), &MeshSettings::new(8));
        assert_eq!(m.elements.len(), 2 * m.faces.len());
        let f = &m.faces[0];
        assert_eq!(m.elements[f.back as usize].normal, -m.elements[f.front as usize].normal);
        assert_eq!(m.element_facing(f, DVec3::new(0.5, 0.5, 1.0)), f.front);
        assert_eq!(m.element_facing(f, DVec3::new(0.5, 0.5, -1.0)), f.back);
    }

    #[test]
    fn degenerate_and_non_finite_triangles_are_dropped() {
        let mut s = quad_scene(false);
        let m = s.add_material(Material::gltf_default());
        let p = vec![
            Vec3::ZERO,
            Vec3::X,
            Vec3::new(2.0, 0.0, 0.0), // collinear
            Vec3::new(f32::NAN, 0.0, 0.0),
            Vec3::Y,
        ];
        s.add_surface("bad", m, p, vec![[0, 1, 2], [0, 3, 4], [0, 0, 4], [0, 1, 4]]).unwrap();
        let mesh = Mesh::build(&s, &MeshSettings::new(100));
        assert_eq!(mesh.stats.degenerate_dropped, 2);
        assert_eq!(mesh.stats.non_finite_dropped, 1);
        assert!(mesh.warnings.iter().any(|w| w.contains("zero-area")));
        assert!(mesh.elements.iter().all(|e| e.area > 0.0 && e.normal.is_finite()));
    }

    #[test]
    fn smoothing_splits_creases_and_sides() {
        // Two quads meeting at 90° in one surface: the shared edge's corners must not share a group.
        let mut s = Scene::new();
        let m = s.add_material(Material { double_sided: true, ..Material::gltf_default() });
        let p = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(1.0, 0.0, 1.0),
            Vec3::new(0.0, 0.0, 1.0),
        ];
        s.add_surface("L", m, p, vec![[0, 1, 2], [0, 2, 3], [0, 5, 4], [0, 4, 1]]).unwrap();
        let mesh = Mesh::build(&s, &MeshSettings::new(8));
        let groups_at = |pos: DVec3| {
            let v = mesh.positions.iter().position(|&q| q == pos).unwrap() as u32;
            let mut g = std::collections::BTreeSet::new();
            for (e, el) in mesh.elements.iter().enumerate() {
                let f = &mesh.faces[el.face as usize];
                for k in 0..3 {
                    if f.v[k] == v {
                        g.insert(mesh.corner_group[3 * e + k]);
                    }
                }
            }
            g.len()
        };
        // Origin: 2 planes × 2 sides.
        assert_eq!(groups_at(DVec3::ZERO), 4);
        // A corner inside one plane: one group per side.
        assert_eq!(groups_at(DVec3::new(0.0, 1.0, 0.0)), 2);
    }

    /// The first surface whose glTF node's name contains `n`.
    fn surface_named(scene: &Scene, n: &str) -> Option<usize> {
        scene.surfaces.iter().position(|s| s.source.node.as_ref().is_some_and(|x| x.to_string().contains(n)))
    }

    /// The Cornell floor is cut along both blocks' footprints: the floor elements the blocks bury
    /// cover exactly the footprints, and none is half under a block.
    #[test]
    fn the_cornell_floor_is_meshed_to_the_blocks() {
        let scene = cornell();
        let named = |n: &str| surface_named(&scene, n);
        let floor = named("floor").expect("a floor") as u32;
        // Footprint area of each block: its vertices at floor height, in angular order.
        let mut footprint = 0.0;
        for name in ["short_block", "tall_block"] {
            let s = &scene.surfaces[named(name).expect("a block")];
            let mut base: Vec<DVec3> = s.positions.iter().filter(|p| p.y.abs() < 1e-6).map(|p| p.as_dvec3()).collect();
            base.sort_by(|a, b| a.to_array().partial_cmp(&b.to_array()).unwrap_or(std::cmp::Ordering::Equal));
            base.dedup();
            assert_eq!(base.len(), 4, "{name}");
            let c = base.iter().sum::<DVec3>() / 4.0;
            base.sort_by(|a, b| (a.z - c.z).atan2(a.x - c.x).total_cmp(&(b.z - c.z).atan2(b.x - c.x)));
            let shoelace: f64 = (0..4).map(|i| base[i].x * base[(i + 1) % 4].z - base[(i + 1) % 4].x * base[i].z).sum();
            footprint += 0.5 * shoelace.abs();
        }
        for contacts in [true, false] {
            let model = crate::model::Model::of(&scene, &MeshSettings { contacts, ..MeshSettings::new(16_000) });
            let mesh = &model.mesh;
            let buried: f64 = mesh
                .elements
                .iter()
                .enumerate()
                .filter(|(e, el)| el.surface == floor && model.accel.buried()[*e])
                .map(|(_, el)| el.area)
                .sum();
            if contacts {
                assert!(mesh.stats.contact.cut >= 2, "{:?}", mesh.stats.contact);
                assert!((buried - footprint).abs() < 1e-9 * footprint, "buried {buried} m², footprints {footprint} m²");
            } else {
                // Without the cut, elements straddle the footprint edges and only whole ones are buried.
                assert!(buried < footprint * 0.99, "buried {buried} m², footprints {footprint} m²");
            }
        }
    }

    /// The Cornell ceiling is cut along the outline of the light 1 mm below it: the ceiling
    /// elements the light buries cover exactly the light's area, and their display values are
    /// zero (the strip the camera sees through the gap is dark, as it is in a path tracer). With
    /// meshing version 2's rules (no covers) elements straddle the outline instead.
    #[test]
    fn the_cornell_floor_is_cut_where_the_light_s_corners_throw_the_short_block_s_corners() {
        let scene = cornell();
        let positions = |n: &str| {
            let s = surface_named(&scene, n).expect("the surface");
            scene.surfaces[s].positions.iter().map(|p| p.as_dvec3()).collect::<Vec<_>>()
        };
        let light = positions("light");
        let block = positions("short_block");
        let top = block.iter().fold(f64::MIN, |m, p| m.max(p.y));
        // Where each light corner throws each corner of the block's top onto the floor (y = 0),
        // inside the room: where the shadows of two of the block's silhouette edges cross, a mesh
        // vertex.
        let mut thrown: Vec<DVec3> = Vec::new();
        for l in &light {
            for v in block.iter().filter(|v| v.y > top - 1e-6) {
                let p = *l + (*v - *l) * (l.y / (l.y - v.y));
                if p.x > 0.01 && p.x < 0.54 && p.z > 0.01 && p.z < 0.55 && !thrown.iter().any(|q| q.distance(p) < 1e-9)
                {
                    thrown.push(p);
                }
            }
        }
        assert!(thrown.len() >= 8, "{} points", thrown.len());
        for penumbrae in [true, false] {
            let mesh = Mesh::build(&scene, &MeshSettings { penumbrae, ..MeshSettings::new(16_000) });
            let on_a_vertex = thrown.iter().filter(|p| mesh.positions.iter().any(|q| q.distance(**p) < 1e-6)).count();
            if penumbrae {
                // Measured 9 of 10: a vertex is made only where two of the lines cross, and not
                // every thrown corner has two silhouette edges through it.
                assert!(on_a_vertex * 4 >= thrown.len() * 3, "{on_a_vertex} of {thrown:?}");
            } else {
                assert_eq!(on_a_vertex, 0);
            }
            // The light is continuous across a penumbra's bounds: no smoothing line is added.
            assert_eq!(mesh.discontinuities.len(), mesh.stats.contact.cover_lines, "{:?}", mesh.stats.contact);
        }
    }

    #[test]
    fn the_cornell_ceiling_is_meshed_to_the_light() {
        let scene = cornell();
        let named = |n: &str| surface_named(&scene, n);
        let ceiling = named("ceiling").expect("a ceiling") as u32;
        let light = named("light").expect("a light") as u32;
        for covers in [true, false] {
            let model = crate::model::Model::of(&scene, &MeshSettings { covers, ..MeshSettings::new(16_000) });
            let mesh = &model.mesh;
            let area = |s: u32| mesh.elements.iter().filter(|el| el.surface == s).map(|el| el.area).sum::<f64>();
            let buried: Vec<usize> = (0..mesh.elements.len())
                .filter(|&e| mesh.elements[e].surface == ceiling && model.accel.buried()[e])
                .collect();
            let buried_area: f64 = buried.iter().map(|&e| mesh.elements[e].area).sum();
            if covers {
                assert_eq!(mesh.stats.contact.cover_lines, 4, "{:?}", mesh.stats.contact);
                assert!(mesh.cover_gap().is_some());
                assert!(
                    (buried_area - area(light)).abs() < 1e-9 * area(light),
                    "buried {buried_area} m², light {} m²",
                    area(light)
                );
                // Every ceiling element lit at 1, the buried ones' corners still show 0.
                let values: Vec<crate::color::Radiosity> = (0..mesh.elements.len())
                    .map(|e| crate::color::Radiosity(if model.accel.buried()[e] { Rgb::ZERO } else { Rgb::splat(1.0) }))
                    .collect();
                let corners = model.shading().corner_values(mesh, &values);
                for &e in &buried {
                    for k in 0..3 {
                        assert_eq!(
                            corners[mesh.corner_group[3 * e + k] as usize].0,
                            Rgb::ZERO,
                            "element {e} corner {k}"
                        );
                    }
                }
            } else {
                assert_eq!(mesh.stats.contact.cover_lines, 0);
                assert!(mesh.cover_gap().is_none());
            }
            // Ceiling elements with corners strictly inside and strictly outside the light's
            // (axis-aligned) outline.
            let lp = &scene.surfaces[light as usize].positions;
            let (lo, hi) = lp.iter().fold((lp[0], lp[0]), |(lo, hi), &p| (lo.min(p), hi.max(p)));
            let (lo, hi) = (lo.as_dvec3(), hi.as_dvec3());
            let tol = 1e-6;
            let straddling = (0..mesh.elements.len())
                .filter(|&e| mesh.elements[e].surface == ceiling)
                .filter(|&e| {
                    let inside = mesh.faces[mesh.elements[e].face as usize].v.map(|v| {
                        let p = mesh.positions[v as usize];
                        if p.x > lo.x + tol && p.x < hi.x - tol && p.z > lo.z + tol && p.z < hi.z - tol {
                            1
                        } else if p.x < lo.x - tol || p.x > hi.x + tol || p.z < lo.z - tol || p.z > hi.z + tol {
                            -1
                        } else {
                            0
                        }
                    });
                    inside.contains(&1) && inside.contains(&-1)
                })
                .count();
            assert_eq!(straddling == 0, covers, "{straddling} ceiling elements straddle the light's outline");
        }
    }
}
