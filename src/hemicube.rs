//! The hemicube: one row of form factors `F_ij` from a point on shooter `i` to every element `j`.
//!
//! Geometry (Cohen & Greenberg 1985; docs/references.md §1): in a local frame at the shooting point
//! (`z` = normal), a full top face at `z = 1` (`x, y ∈ [−1, 1]`) and four half side faces at
//! `x = ±1`, `y = ±1` (`z ∈ [0, 1]`), `R` pixels along a full edge (`3R²` pixels in all). Each face is
//! a 90° perspective view rendered into an item buffer (element id) with a z-buffer; the form factor
//! to element `j` is the sum of the delta form factors of the pixels it owns.
//!
//! Delta form factors are computed **exactly**: each pixel's weight is the point-to-rectangle form
//! factor of that pixel (Lambert's contour integral, [`crate::analytic::point_to_polygon`]), not the
//! pixel-centre approximation `ΔA / (π (x² + y² + 1)²)`. Exact weights tile the hemisphere, so they
//! sum to 1 (to ~1e-12 in f64) at every resolution, where centre weights are off by ≈ 0.54/R².
//!
//! Clipping: each face frustum's four side planes, the near plane, and for side faces the shooter's
//! tangent plane (`z ≥ 0`). The eye sits slightly above the shooter (see the solver), so coplanar
//! neighbours fall just below the tangent plane and are clipped rather than z-fighting.

use crate::accel::draw::{DrawList, NO_TREE};
use crate::analytic::point_to_polygon;
use crate::cancel::{Interrupt, Interrupted};
use crate::mesh::NO_ELEMENT;
use crate::raster::{self, Classify, ClipVertex, FixedVertex, Plane, Polygon, Viewport};
use glam::{DVec3, Vec3};

/// Item-buffer value of a pixel that sees nothing (the direction escapes the scene).
pub const BACKGROUND: u32 = u32::MAX;
/// Item-buffer value of a pixel that sees the non-radiating side of a single-sided face: the light
/// landing there is absorbed.
pub const OCCLUDER: u32 = u32::MAX - 1;

/// Item-buffer flag of a pixel whose element is found after rendering, from the point it sees.
const TREE: u32 = 1 << 31;

/// The five faces, in the order their buffers are kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaceKind {
    Top,
    PosX,
    NegX,
    PosY,
    NegY,
}

pub const FACES: [FaceKind; 5] = [FaceKind::Top, FaceKind::PosX, FaceKind::NegX, FaceKind::PosY, FaceKind::NegY];

impl FaceKind {
    /// Local (x, y, z) → this face's clip space (a, b, w, d): `a`, `b` across the face, `w` along its
    /// view axis (also the depth `d`). Side faces keep `b = z` (elevation), so all four share one
    /// weight table.
    #[inline(always)]
    fn to_clip(self, p: Vec3) -> [f32; 4] {
        match self {
            FaceKind::Top => [p.x, p.y, p.z, p.z],
            FaceKind::PosX => [p.y, p.z, p.x, p.x],
            FaceKind::NegX => [p.y, p.z, -p.x, -p.x],
            FaceKind::PosY => [p.x, p.z, p.y, p.y],
            FaceKind::NegY => [p.x, p.z, -p.y, -p.y],
        }
    }

    fn is_top(self) -> bool {
        self == FaceKind::Top
    }
}

/// Exact delta form factors for one resolution (computed once, shared by every shot).
#[derive(Clone, Debug)]
pub struct DeltaFormFactors {
    pub resolution: usize,
    /// `R × R`, row `j` spans `y ∈ [−1 + 2j/R, −1 + 2(j+1)/R]`.
    pub top: Vec<f64>,
    /// `R × R/2`, row `j` spans elevation `z ∈ [2j/R, 2(j+1)/R]`; the same for all four sides.
    /// Kept in f64 so the shot-by-shot power balance closes to rounding.
    pub side: Vec<f64>,
}

impl DeltaFormFactors {
    /// `resolution` must be even and at least 2.
    pub fn new(resolution: usize) -> Self {
        assert!(resolution >= 2 && resolution.is_multiple_of(2), "hemicube resolution must be even");
        let r = resolution;
        let edge = |i: usize| -1.0 + 2.0 * i as f64 / r as f64;
        let mut top = vec![0.0f64; r * r];
        // The top face is symmetric in x and y: compute one quadrant, mirror it.
        let h = r / 2;
        for j in h..r {
            for i in h..r {
                let (x0, x1, y0, y1) = (edge(i), edge(i + 1), edge(j), edge(j + 1));
                let w = point_to_polygon(
                    DVec3::ZERO,
                    DVec3::Z,
                    &[
                        DVec3::new(x0, y0, 1.0),
                        DVec3::new(x1, y0, 1.0),
                        DVec3::new(x1, y1, 1.0),
                        DVec3::new(x0, y1, 1.0),
                    ],
                );
                for (jj, ii) in [(j, i), (r - 1 - j, i), (j, r - 1 - i), (r - 1 - j, r - 1 - i)] {
                    top[jj * r + ii] = w;
                }
            }
        }
        // Side face on the plane "w = 1" with normal along the elevation axis: points (a, 1, b).
        let mut side = vec![0.0f64; r * h];
        for j in 0..h {
            for i in h..r {
                let (a0, a1) = (edge(i), edge(i + 1));
                let (b0, b1) = (2.0 * j as f64 / r as f64, 2.0 * (j + 1) as f64 / r as f64);
                let w = point_to_polygon(
                    DVec3::ZERO,
                    DVec3::Z,
                    &[
                        DVec3::new(a0, 1.0, b0),
                        DVec3::new(a1, 1.0, b0),
                        DVec3::new(a1, 1.0, b1),
                        DVec3::new(a0, 1.0, b1),
                    ],
                );
                side[j * r + i] = w;
                side[j * r + (r - 1 - i)] = w;
            }
        }
        DeltaFormFactors { resolution, top, side }
    }

    /// Sum over all `3R²` pixels (top once, the side table four times), in f64.
    pub fn total(&self) -> f64 {
        let t: f64 = self.top.iter().sum();
        let s: f64 = self.side.iter().sum();
        t + 4.0 * s
    }

    fn weights(&self, face: FaceKind) -> &[f64] {
        if face.is_top() {
            &self.top
        } else {
            &self.side
        }
    }
}

/// Where one hemicube's light went, as fractions of the shooter's power (they sum to 1).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Coverage {
    /// Landed on radiating element sides (Σ_j F_ij).
    pub elements: f64,
    /// Hit the non-radiating back of a single-sided face (absorbed).
    pub occluders: f64,
    /// Saw nothing (left the scene).
    pub escaped: f64,
}

/// One face's item and depth buffers.
#[derive(Clone, Debug)]
struct FaceBuffer {
    face: FaceKind,
    /// Index of the face in [`FACES`] (the vertex face code).
    code: u8,
    /// A row slot (element, "nothing seen", "a non-radiating back seen"), or [`TREE`] | `2 t + side`
    /// for a pixel of draw tree `t`.
    item: Vec<u32>,
    /// Depth key `1/w`: larger is nearer; 0 is "infinitely far".
    depth: Vec<f32>,
    /// Root coordinates times the depth key, for pixels of draw triangles that hold a tree.
    uv: Vec<[f32; 2]>,
}

/// The faces one thread renders, with its own share of the form-factor row.
#[derive(Clone, Debug)]
struct FaceGroup {
    buffers: Vec<FaceBuffer>,
    /// The same faces at half the resolution (see [`Resolution::Half`]).
    coarse: Vec<FaceBuffer>,
    /// The same faces at twice the resolution ([`Resolution::Double`]), made at the first such shot.
    fine: Vec<FaceBuffer>,
    /// Which of the five faces (indices into `FACES`).
    faces: Vec<usize>,
    /// Σ ΔF per element for this group's faces, then one slot for "nothing seen" and one for
    /// "a non-radiating back seen" (so the per-pixel sum needs no branch); zeroed by `drain`.
    row: Vec<f64>,
}

/// Vertex codes beyond the five faces.
const BELOW_HORIZON: u8 = 5;
const INSIDE_NEAR: u8 = 6;

/// The face whose frustum contains local point `p` (ties go to the top, then ±x), or a code saying
/// it lies below the horizon or nearer than `near`.
#[inline(always)]
fn vertex_face(p: Vec3, near: f32) -> u8 {
    if p.z < 0.0 {
        return BELOW_HORIZON;
    }
    let (ax, ay) = (p.x.abs(), p.y.abs());
    let (code, w) = if p.z >= ax && p.z >= ay {
        (0, p.z)
    } else if ax >= ay {
        (if p.x > 0.0 { 1 } else { 2 }, ax)
    } else {
        (if p.y > 0.0 { 3 } else { 4 }, ay)
    };
    if w < near {
        INSIDE_NEAR
    } else {
        code
    }
}

/// Z-buffered item write of one projected triangle. With `UV`, each pixel it wins also keeps
/// `Σ λ_k z_k (u_k, v_k)` from the vertices' `attr = z (u, v)` (root coordinates times the depth key
/// `z = 1/w`), so that dividing by the pixel's depth gives the perspective-correct `(u, v)`.
#[inline(always)]
fn write<const UV: bool>(buf: &mut FaceBuffer, vp: &Viewport, st: &[FixedVertex; 3], attr: &[[f32; 2]; 3], id: u32) {
    let width = vp.width;
    raster::fill_fixed(st, width, 0..vp.height, |fr| {
        let i = fr.y * width + fr.x;
        if fr.z > buf.depth[i] {
            buf.depth[i] = fr.z;
            buf.item[i] = id;
            if UV {
                let l = fr.lambda;
                buf.uv[i] = [
                    l[0] * attr[0][0] + l[1] * attr[1][0] + l[2] * attr[2][0],
                    l[0] * attr[0][1] + l[1] * attr[1][1] + l[2] * attr[2][1],
                ];
            }
        }
    });
}

/// What every face group of one shot reads.
struct Shot<'a> {
    local: &'a [Vec3],
    draw: &'a DrawList,
    /// Per draw triangle: what its pixels hold (see [`FaceBuffer::item`]), or [`BACKGROUND`] to skip.
    items: &'a [u32],
    vertex_face: &'a [u8],
    vertex_screen: &'a [FixedVertex],
    top_planes: [Plane; 5],
    side_planes: [Plane; 5],
    top_vp: Viewport,
    side_vp: Viewport,
    /// Row slot of "nothing seen"; the next one is "a non-radiating back seen".
    background_slot: usize,
}

impl FaceGroup {
    fn owns(&self, code: u8) -> Option<usize> {
        self.buffers.iter().position(|b| b.code == code)
    }

    fn render(&mut self, shot: &Shot<'_>, interrupted: Interrupt<'_>) -> Result<(), Interrupted> {
        let background = shot.background_slot as u32;
        for b in &mut self.buffers {
            b.item.fill(background);
            b.depth.fill(0.0);
        }
        let (vf, vs) = (shot.vertex_face, shot.vertex_screen);
        for (k, (t, &id)) in shot.draw.tris.iter().zip(shot.items).enumerate() {
            if crate::cancel::due(k, interrupted) {
                return Err(Interrupted);
            }
            if id == BACKGROUND {
                continue;
            }
            let tree = id & TREE != 0;
            let [i0, i1, i2] = t.map(|i| i as usize);
            let code = vf[i0];
            if (code as usize) < FACES.len() && code == vf[i1] && code == vf[i2] {
                if let Some(b) = self.owns(code) {
                    let vp = if code == 0 { &shot.top_vp } else { &shot.side_vp };
                    let st = [vs[i0], vs[i1], vs[i2]];
                    let buf = &mut self.buffers[b];
                    if tree {
                        write::<true>(buf, vp, &st, &[[0.0, 0.0], [st[1].z, 0.0], [0.0, st[2].z]], id);
                    } else {
                        write::<false>(buf, vp, &st, &[[0.0; 2]; 3], id);
                    }
                }
                continue;
            }
            let p = [shot.local[i0], shot.local[i1], shot.local[i2]];
            // Entirely on or behind the shooter's tangent plane: invisible from every face.
            if p[0].z <= 0.0 && p[1].z <= 0.0 && p[2].z <= 0.0 {
                continue;
            }
            for buf in &mut self.buffers {
                let face = buf.face;
                let cv = [
                    ClipVertex { p: face.to_clip(p[0]), bary: [1.0, 0.0, 0.0] },
                    ClipVertex { p: face.to_clip(p[1]), bary: [0.0, 1.0, 0.0] },
                    ClipVertex { p: face.to_clip(p[2]), bary: [0.0, 0.0, 1.0] },
                ];
                let (planes, vp) =
                    if face.is_top() { (&shot.top_planes, &shot.top_vp) } else { (&shot.side_planes, &shot.side_vp) };
                let mut poly = Polygon::triangle(cv);
                match raster::classify(&cv, planes) {
                    Classify::Outside => continue,
                    Classify::Inside => {}
                    Classify::Straddles(mask) => raster::clip(&mut poly, planes, mask),
                }
                raster::for_each_triangle(&poly, vp, |st| {
                    let fixed = st.map(|v| v.snapped());
                    if tree {
                        // The clipped vertex's barycentrics in the root are its (1 − u − v, u, v).
                        let attr = st.map(|v| [v.inv_w * v.bary[1], v.inv_w * v.bary[2]]);
                        write::<true>(buf, vp, &fixed, &attr, id);
                    } else {
                        write::<false>(buf, vp, &fixed, &[[0.0; 2]; 3], id);
                    }
                });
            }
        }
        Ok(())
    }

    /// Sums pixel weights into this group's row: a pixel of a tree is resolved to the leaf that
    /// holds the point it sees (from its homogeneous root coordinates, without a division).
    fn accumulate(&mut self, delta: &DeltaFormFactors, draw: &DrawList, occluder: usize) {
        // Valid element ids are below the occluder slot, NO_ELEMENT (u32::MAX) above it.
        let occluder = occluder as u32;
        for buf in &self.buffers {
            let w = delta.weights(buf.face);
            for (i, (&id, &dw)) in buf.item.iter().zip(w).enumerate() {
                let slot = if id & TREE == 0 {
                    id
                } else {
                    let tree = &draw.trees[((id & !TREE) >> 1) as usize];
                    let [uw, vw] = buf.uv[i];
                    tree.element(tree.leaf(uw, vw, buf.depth[i]), (id & 1) as usize).min(occluder)
                };
                self.row[slot as usize] += dw;
            }
        }
    }
}

/// The pixel grid of one shot, relative to the hemicube's resolution R.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resolution {
    /// R/2: a quarter of the pixels, for shots carrying little power.
    Half,
    /// R.
    Full,
    /// 2R (four times the pixels), for the few shots that carry most of the light; R itself where
    /// 2R would exceed [`MAX_DOUBLE`].
    Double,
}

/// [`Resolution::Double`] is not used beyond this many pixels along the top face (2048² pixels
/// would need 190 MiB of buffers).
pub const MAX_DOUBLE: usize = 1024;

fn face_buffers(r: usize, faces: &[usize]) -> Vec<FaceBuffer> {
    faces
        .iter()
        .map(|&i| {
            let f = FACES[i];
            let n = if f.is_top() { r * r } else { r * r / 2 };
            FaceBuffer { face: f, code: i as u8, item: vec![BACKGROUND; n], depth: vec![0.0; n], uv: vec![[0.0; 2]; n] }
        })
        .collect()
}

/// Reusable hemicube rasteriser: no allocation per shot. The five faces are rendered by two groups
/// in parallel (top + one side, three sides: about half the work each); their rows are combined in a
/// fixed order, so results do not depend on thread timing.
#[derive(Clone, Debug)]
pub struct Hemicube {
    pub delta: DeltaFormFactors,
    /// Σ of all pixel weights (1 to rounding).
    total: f64,
    /// The weights at half the resolution, and their sum.
    coarse: DeltaFormFactors,
    coarse_total: f64,
    /// The weights at twice the resolution and their sum, made at the first such shot.
    fine: Option<(DeltaFormFactors, f64)>,
    groups: [FaceGroup; 2],
    /// Per-shot scratch: each vertex's face code and projection, each draw triangle's item.
    vertex_face: Vec<u8>,
    vertex_screen: Vec<FixedVertex>,
    items: Vec<u32>,
}

impl Hemicube {
    /// A hemicube of `resolution` for scenes of up to `elements` element ids (with a second set of
    /// buffers at half the resolution, for [`Hemicube::render`]'s `coarse` shots).
    pub fn new(resolution: usize, elements: usize) -> Self {
        let delta = DeltaFormFactors::new(resolution);
        let coarse = DeltaFormFactors::new((resolution / 4 * 2).max(2));
        let group = |faces: &[usize]| FaceGroup {
            buffers: face_buffers(delta.resolution, faces),
            coarse: face_buffers(coarse.resolution, faces),
            fine: Vec::new(),
            faces: faces.to_vec(),
            row: vec![0.0; elements + 2],
        };
        Hemicube {
            total: delta.total(),
            coarse_total: coarse.total(),
            fine: None,
            groups: [group(&[0, 1]), group(&[2, 3, 4])],
            delta,
            coarse,
            vertex_face: Vec::new(),
            vertex_screen: Vec::new(),
            items: Vec::new(),
        }
    }

    pub fn resolution(&self) -> usize {
        self.delta.resolution
    }

    /// Renders the item buffers and sums one row of form factors (read it with [`Hemicube::drain`]).
    /// `local` holds the draw list's vertices in the shooter's frame (eye at the origin, normal +z);
    /// draw triangle `k` shows side `sides[k]` (0 front, 1 back), or is an [`OCCLUDER`], or is skipped
    /// ([`BACKGROUND`]). Geometry closer than `near` along a face's axis is clipped. `interrupted` is
    /// polled every few thousand triangles; on interruption the row is left empty. `resolution`
    /// picks the pixel grid, each with its own exact weights.
    pub fn render(
        &mut self,
        local: &[Vec3],
        draw: &DrawList,
        sides: &[u32],
        near: f32,
        resolution: Resolution,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        let resolution = match resolution {
            Resolution::Double if 2 * self.delta.resolution > MAX_DOUBLE => Resolution::Full,
            r => r,
        };
        if resolution == Resolution::Double && self.fine.is_none() {
            let fine = DeltaFormFactors::new(2 * self.delta.resolution);
            let total = fine.total();
            for g in &mut self.groups {
                g.fine = face_buffers(fine.resolution, &g.faces);
            }
            self.fine = Some((fine, total));
        }
        self.swap_resolution(resolution);
        let result = self.render_at(local, draw, sides, near, interrupted);
        self.swap_resolution(resolution);
        result
    }

    /// Swaps the buffers and weights of `resolution` with the full ones (an involution).
    fn swap_resolution(&mut self, resolution: Resolution) {
        match resolution {
            Resolution::Full => {}
            Resolution::Half => {
                std::mem::swap(&mut self.delta, &mut self.coarse);
                std::mem::swap(&mut self.total, &mut self.coarse_total);
                for g in &mut self.groups {
                    std::mem::swap(&mut g.buffers, &mut g.coarse);
                }
            }
            Resolution::Double => {
                if let Some((delta, total)) = &mut self.fine {
                    std::mem::swap(&mut self.delta, delta);
                    std::mem::swap(&mut self.total, total);
                    for g in &mut self.groups {
                        std::mem::swap(&mut g.buffers, &mut g.fine);
                    }
                }
            }
        }
    }

    fn render_at(
        &mut self,
        local: &[Vec3],
        draw: &DrawList,
        sides: &[u32],
        near: f32,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        let r = self.delta.resolution;
        let common = [
            Plane { c: [-1.0, 0.0, 1.0, 0.0], k: 0.0 },
            Plane { c: [1.0, 0.0, 1.0, 0.0], k: 0.0 },
            Plane { c: [0.0, -1.0, 1.0, 0.0], k: 0.0 },
            Plane { c: [0.0, 0.0, 0.0, 1.0], k: -near },
        ];
        let half = r as f32 * 0.5;
        let top_vp = Viewport { sx: half, cx: half, sy: half, cy: half, width: r, height: r, perspective: true };
        let side_vp = Viewport { sx: half, cx: half, sy: half, cy: 0.0, width: r, height: r / 2, perspective: true };

        // Per vertex: the one face whose frustum holds it, and its projection there. A triangle whose
        // three vertices share a face lies inside that frustum (frusta are convex): it is drawn on that
        // face alone, without clipping, from the same projected vertices the clipping path would
        // compute, so shared edges stay watertight between the two paths.
        self.vertex_face.clear();
        self.vertex_screen.clear();
        for &p in local {
            let code = vertex_face(p, near);
            self.vertex_face.push(code);
            let screen = if (code as usize) < FACES.len() {
                let vp = if code == 0 { &top_vp } else { &side_vp };
                vp.project(&ClipVertex { p: FACES[code as usize].to_clip(p), bary: [0.0; 3] }).snapped()
            } else {
                FixedVertex::default()
            };
            self.vertex_screen.push(screen);
        }
        // A single face's pixels name its row slot at once; a tree's name the triangle and side.
        let occluder = (self.groups[0].row.len() - 1) as u32;
        self.items.clear();
        self.items.extend(sides.iter().enumerate().map(|(k, &side)| match side {
            BACKGROUND => BACKGROUND,
            OCCLUDER => occluder,
            _ => match draw.tree[k] {
                NO_TREE => match draw.elements[draw.face[k] as usize][side as usize] {
                    NO_ELEMENT => occluder,
                    e => e,
                },
                t => TREE | (2 * t + side),
            },
        }));
        let shot = Shot {
            local,
            draw,
            items: &self.items,
            vertex_face: &self.vertex_face,
            vertex_screen: &self.vertex_screen,
            top_planes: [common[0], common[1], common[2], common[3], Plane { c: [0.0, 1.0, 1.0, 0.0], k: 0.0 }],
            side_planes: [common[0], common[1], common[2], common[3], Plane { c: [0.0, 1.0, 0.0, 0.0], k: 0.0 }],
            top_vp,
            side_vp,
            background_slot: self.groups[0].row.len() - 2,
        };
        let delta = &self.delta;
        let background = shot.background_slot;
        let run = |g: &mut FaceGroup| g.render(&shot, interrupted).map(|()| g.accumulate(delta, draw, background + 1));
        let [g0, g1] = &mut self.groups;
        let (a, b) = rayon::join(|| run(g0), || run(g1));
        let n = g0.row.len() - 2;
        if a.is_err() || b.is_err() {
            self.drain(|_, _| {});
            return Err(Interrupted);
        }
        let escaped = g0.row[n] + g1.row[n];
        let occluders = g0.row[n + 1] + g1.row[n + 1];
        // Every pixel is one of the three; the weights sum to `total` (1 to rounding).
        Ok(Coverage { elements: (self.total - escaped - occluders).max(0.0), occluders, escaped })
    }

    /// Hands each element of the last row with its form factor to `f` (in element order, each
    /// once) and clears the row. O(elements): cheaper than tracking touched entries per pixel.
    pub fn drain(&mut self, mut f: impl FnMut(usize, f64)) {
        let [g0, g1] = &mut self.groups;
        let n = g0.row.len() - 2;
        for (j, (a, b)) in g0.row[..n].iter_mut().zip(&mut g1.row[..n]).enumerate() {
            let v = *a + *b;
            if v != 0.0 {
                *a = 0.0;
                *b = 0.0;
                f(j, v);
            }
        }
        for g in [g0, g1] {
            g.row[n] = 0.0;
            g.row[n + 1] = 0.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delta_form_factors_sum_to_one_at_every_resolution() {
        for r in [2, 4, 8, 16, 32, 64, 100, 128, 256, 512] {
            let d = DeltaFormFactors::new(r);
            let total: f64 = FACES.iter().map(|&f| d.weights(f).iter().sum::<f64>()).sum();
            assert!((total - 1.0).abs() < 1e-12, "R = {r}: Σ ΔF = {total}");
            assert!((d.total() - total).abs() < 1e-15, "R = {r}: {} against {total}", d.total());
        }
    }

    #[test]
    fn face_totals_match_the_exact_split() {
        // docs/references.md §1.2: top 0.554126, each side 0.111468.
        let d = DeltaFormFactors::new(64);
        let top: f64 = d.top.iter().sum();
        let side: f64 = d.side.iter().sum();
        assert!((top - 0.554126).abs() < 1e-6, "{top}");
        assert!((side - 0.111468).abs() < 1e-6, "{side}");
        // Away from the horizon the exact weight is close to the pixel-centre formula
        // ΔA / (π (x² + y² + 1)²), ΔA = (2/R)².
        let r = 64;
        for (i, j) in [(32, 32), (40, 50), (63, 63)] {
            let (x, y) = (-1.0 + (2 * i + 1) as f64 / r as f64, -1.0 + (2 * j + 1) as f64 / r as f64);
            let approx = (4.0 / (r * r) as f64) / (std::f64::consts::PI * (x * x + y * y + 1.0).powi(2));
            let exact = d.top[j * r + i];
            assert!((exact / approx - 1.0).abs() < 1e-3, "pixel {i},{j}: {exact} vs {approx}");
        }
    }

    /// A vertex's code names the one face whose frustum holds it, in `FACES` order, so the fast path
    /// draws it there unclipped; below the horizon or nearer than `near` it gets a code that sends its
    /// triangles to the clipper, which alone cuts them at the horizon and the near plane.
    #[test]
    fn vertex_codes_name_the_frustum_or_send_to_the_clipper() {
        let near = 1e-3;
        let cases = [
            (Vec3::new(0.1, -0.2, 1.0), 0),
            (Vec3::new(2.0, 0.5, 1.0), 1),
            (Vec3::new(-2.0, 0.5, 1.0), 2),
            (Vec3::new(0.5, 2.0, 1.0), 3),
            (Vec3::new(0.5, -2.0, 1.0), 4),
            (Vec3::new(0.0, 0.0, 1.0), 0),
            (Vec3::new(1.0, 1.0, 1.0), 0),
            (Vec3::new(1.0, -1.0, 0.5), 1),
            (Vec3::new(0.3, 0.2, -0.01), BELOW_HORIZON),
            (Vec3::new(1e-4, -2e-4, 5e-4), INSIDE_NEAR),
            (Vec3::new(5e-4, 0.0, 1e-5), INSIDE_NEAR),
        ];
        for (p, code) in cases {
            assert_eq!(vertex_face(p, near), code, "{p}");
            if (code as usize) < FACES.len() {
                let [x, y, _, w] = FACES[code as usize].to_clip(p);
                assert!(w > 0.0 && x.abs() <= w && y.abs() <= w, "{p} is inside face {code}'s frustum");
            }
        }
    }

    /// A closed box around the eye: every pixel of every face must be owned by some face of it.
    #[test]
    fn a_closed_cube_around_the_eye_covers_every_pixel() {
        // Unit cube centred near the origin, triangulated, all ids 0..12.
        let c = [
            Vec3::new(-1.0, -1.0, -0.3),
            Vec3::new(1.3, -1.0, -0.3),
            Vec3::new(1.3, 0.9, -0.3),
            Vec3::new(-1.0, 0.9, -0.3),
            Vec3::new(-1.0, -1.0, 1.7),
            Vec3::new(1.3, -1.0, 1.7),
            Vec3::new(1.3, 0.9, 1.7),
            Vec3::new(-1.0, 0.9, 1.7),
        ];
        let quads = [[0, 1, 2, 3], [4, 7, 6, 5], [0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0]];
        let mut tris = Vec::new();
        for q in quads {
            tris.push([q[0], q[1], q[2]]);
            tris.push([q[0], q[2], q[3]]);
        }
        let ids: Vec<u32> = (0..tris.len() as u32).collect();
        for (r, level) in [
            (8, Resolution::Full),
            (50, Resolution::Full),
            (128, Resolution::Full),
            (128, Resolution::Half),
            (4, Resolution::Half),
            (8, Resolution::Double),
            (64, Resolution::Double),
        ] {
            let mut h = Hemicube::new(r, tris.len());
            let cov = h.render(&c, &DrawList::flat(&tris, &ids), &vec![0; tris.len()], 1e-4, level, &|| false).unwrap();
            assert_eq!(h.resolution(), r, "the full resolution is back after a {level:?} shot");
            let mut touched = Vec::new();
            h.drain(|j, _| touched.push(j));
            assert!(cov.escaped == 0.0, "R = {r}: {cov:?}");
            assert!((cov.elements - 1.0).abs() < 1e-6);
            let mut sorted = touched.clone();
            sorted.sort_unstable();
            sorted.dedup();
            assert_eq!(sorted.len(), touched.len(), "each element listed once");
        }
        // A triangle whose side is BACKGROUND is skipped: with the top quad's two, what they
        // would cover escapes (their form factor from the eye), and they are in no row.
        let mut sides = vec![0; tris.len()];
        sides[2..4].fill(BACKGROUND);
        let mut h = Hemicube::new(64, tris.len());
        let cov = h.render(&c, &DrawList::flat(&tris, &ids), &sides, 1e-4, Resolution::Full, &|| false).unwrap();
        h.drain(|j, _| assert!(j != 2 && j != 3, "a skipped triangle, {j}, got a factor"));
        let top = [4, 7, 6, 5].map(|k: usize| c[k].as_dvec3());
        let exact = crate::analytic::point_to_polygon(DVec3::ZERO, DVec3::Z, &top);
        assert!((cov.escaped - exact).abs() < 0.01 * exact, "{cov:?} against {exact}");
        assert!((cov.elements + cov.escaped - 1.0).abs() < 1e-6, "{cov:?}");
    }

    #[test]
    fn geometry_behind_the_shooter_contributes_nothing() {
        let tris = [[0, 1, 2]];
        let verts = [Vec3::new(-5.0, -5.0, -0.1), Vec3::new(5.0, -5.0, -0.1), Vec3::new(0.0, 5.0, -2.0)];
        let mut h = Hemicube::new(16, 1);
        let one = DrawList::flat(&tris, &[0]);
        let cov = h.render(&verts, &one, &[0], 1e-4, Resolution::Full, &|| false).unwrap();
        h.drain(|_, _| panic!("nothing is visible"));
        assert_eq!(cov.elements, 0.0);
        assert!((cov.escaped - 1.0).abs() < 1e-6);
        // Straddling the tangent plane: only the upper part counts, and it lands on side faces only.
        let verts = [Vec3::new(-5.0, 1.0, -1.0), Vec3::new(5.0, 1.0, -1.0), Vec3::new(0.0, 1.0, 1.0)];
        h.render(&verts, &one, &[0], 1e-4, Resolution::Full, &|| false).unwrap();
        let mut f = [0.0; 1];
        h.drain(|j, v| f[j] += v);
        let exact = crate::analytic::point_to_polygon(
            DVec3::ZERO,
            DVec3::Z,
            &crate::analytic::clip_to_hemisphere(DVec3::ZERO, DVec3::Z, &verts.map(|v| v.as_dvec3())),
        );
        assert!((f[0] - exact).abs() < 0.02 * exact, "{} vs {exact}", f[0]);
    }

    fn cornell_mesh(elements: usize) -> crate::mesh::Mesh {
        use crate::mesh::{Mesh, MeshSettings};
        Mesh::build(&crate::scene::default_scene(), &MeshSettings::new(elements))
    }

    /// One shot from just above element `k`'s centroid: where its light went, and its row.
    fn shoot(
        h: &mut Hemicube,
        mesh: &crate::mesh::Mesh,
        draw: &DrawList,
        k: usize,
        resolution: Resolution,
    ) -> (Coverage, Vec<f64>) {
        let e = &mesh.elements[k];
        let eye = e.centroid + e.normal * (1e-4 * e.area.sqrt());
        let (tx, ty) = e.normal.any_orthonormal_pair();
        let (mut local, mut sides) = (vec![Vec3::ZERO; draw.positions.len()], vec![0; draw.tris.len()]);
        crate::formfactor::hemicube::view(mesh, draw, eye, [tx, ty, e.normal], &mut local, &mut sides);
        let cov = h.render(&local, draw, &sides, 1e-6, resolution, &|| false).unwrap();
        let mut row = vec![0.0; mesh.elements.len()];
        h.drain(|j, v| row[j] += v);
        (cov, row)
    }

    /// Drawing each patch as one tree and resolving every pixel to the leaf holding its point gives
    /// the row that drawing each face on its own gives: the point of [`DrawList`]'s trees. On the
    /// Cornell box, and on a refined floor under a ceiling, whose first tree is in sight (its front's
    /// pixels hold `TREE` alone).
    #[test]
    fn trees_give_the_row_of_their_faces_drawn_one_by_one() {
        let floor_and_ceiling = {
            let mut s = crate::scene::Scene::new();
            let m = crate::formfactor::tests::grey(&mut s);
            let grid = crate::formfactor::tests::grid;
            // Off the pixel grid: aligned, the elements' diagonals run through pixel centres.
            let o = Vec3::new(0.0123, 0.0371, 0.0);
            grid(&mut s, m, o, (Vec3::X, 1), (Vec3::Y, 1));
            grid(&mut s, m, o + Vec3::Z * 1.0137, (Vec3::Y, 1), (Vec3::X, 1));
            crate::mesh::Mesh::build(&s, &crate::mesh::MeshSettings::new(500))
        };
        // The Cornell box's first tree is under a block.
        for (name, mesh, tree_0_seen) in
            [("Cornell box", cornell_mesh(2000), false), ("floor and ceiling", floor_and_ceiling, true)]
        {
            let trees = DrawList::build(&mesh);
            let in_trees = trees.tree.iter().filter(|&&t| t != NO_TREE).count();
            assert!(in_trees * 4 > trees.tris.len(), "{name}: mostly trees");
            let faces = DrawList {
                positions: mesh.positions.clone(),
                tris: mesh.faces.iter().map(|f| f.v).collect(),
                face: (0..mesh.faces.len() as u32).collect(),
                tree: vec![NO_TREE; mesh.faces.len()],
                trees: Vec::new(),
                tree_faces: Vec::new(),
                elements: mesh.faces.iter().map(|f| [f.front, f.back]).collect(),
            };
            let n = mesh.elements.len();
            let mut h = Hemicube::new(128, n);
            // The element that sees the front of tree 0 best.
            let tree_0: Vec<usize> =
                trees.tree_faces[0].iter().map(|&f| trees.elements[f as usize][0] as usize).collect();
            let front_of_tree_0 = {
                let e = &mesh.elements[tree_0[0]];
                let seen = |k: &usize| {
                    let r = &mesh.elements[*k];
                    let d = e.centroid - r.centroid;
                    (r.normal.dot(d) * -e.normal.dot(d)).max(0.0) / d.length_squared().powi(2).max(1e-12)
                };
                (0..n).max_by(|a, b| seen(a).total_cmp(&seen(b))).expect("elements")
            };
            let mut worst: f64 = 0.0;
            for k in [n / 5, 2 * n / 5, 3 * n / 5, 4 * n / 5, n - 1, front_of_tree_0] {
                let (ct, rt) = shoot(&mut h, &mesh, &trees, k, Resolution::Full);
                let (cf, rf) = shoot(&mut h, &mesh, &faces, k, Resolution::Full);
                assert!((ct.elements - cf.elements).abs() < 1e-4, "{name}, element {k}: {ct:?} vs {cf:?}");
                let total: f64 = rf.iter().sum();
                assert!(total > 0.0, "{name}, element {k} sees no element");
                let moved: f64 = rt.iter().zip(&rf).map(|(a, b)| (a - b).abs()).sum();
                worst = worst.max(moved / total);
            }
            let (_, row) = shoot(&mut h, &mesh, &trees, front_of_tree_0, Resolution::Full);
            assert_eq!(tree_0.iter().any(|&e| row[e] > 0.0), tree_0_seen, "{name}: tree 0 in sight");
            // Only pixels whose centre lies on a split line can change hands.
            assert!(worst < 5e-3, "{name}: {worst}");
        }
    }

    /// Every pixel's weight goes to exactly one of the row, the occluders and the sky, at every
    /// resolution: the row drained is `Coverage::elements`, and the three sum to the total (1).
    /// The Cornell box is open at the front and its walls are single-sided, so the shots between them
    /// meet all three.
    #[test]
    fn the_row_and_the_coverage_account_for_every_pixel() {
        let mesh = cornell_mesh(2000);
        let draw = DrawList::build(&mesh);
        let n = mesh.elements.len();
        let mut h = Hemicube::new(64, n);
        let mut seen = [0.0f64; 3];
        for k in [0, n / 3, 2 * n / 3, n - 1] {
            let mut rows = Vec::new();
            for resolution in [Resolution::Half, Resolution::Full, Resolution::Double] {
                let (c, row) = shoot(&mut h, &mesh, &draw, k, resolution);
                let drained: f64 = row.iter().sum();
                assert!(row.iter().all(|&f| f >= 0.0), "element {k}, {resolution:?}");
                assert!((drained - c.elements).abs() < 1e-9, "element {k}, {resolution:?}: {drained} vs {c:?}");
                seen = [seen[0].max(c.elements), seen[1].max(c.occluders), seen[2].max(c.escaped)];
                let sum = c.elements + c.occluders + c.escaped;
                assert!((sum - 1.0).abs() < 1e-9, "element {k}, {resolution:?}: {c:?}");
                rows.push(row);
            }
            // Each resolution samples its own pixel centres, so some factor differs between them.
            assert!(rows[0] != rows[1] && rows[1] != rows[2] || rows[1].iter().all(|&f| f == 0.0), "element {k}");
        }
        assert!(seen.iter().all(|&s| s > 1e-3), "each share is met: {seen:?}");
    }

    /// Below [`MAX_DOUBLE`] a shot asked for at twice the resolution is drawn at 2R; past it, at
    /// the hemicube's own: no finer buffers are made, and the row is the full resolution's.
    #[test]
    fn double_resolution_stops_at_its_cap() {
        let mesh = cornell_mesh(500);
        let draw = DrawList::build(&mesh);
        let n = mesh.elements.len();
        for (r, fine) in [(MAX_DOUBLE / 2, true), (MAX_DOUBLE / 2 + 2, false)] {
            let mut h = Hemicube::new(r, n);
            let (_, full) = shoot(&mut h, &mesh, &draw, n / 2, Resolution::Full);
            let (_, double) = shoot(&mut h, &mesh, &draw, n / 2, Resolution::Double);
            assert_eq!(h.fine.as_ref().map(|f| f.0.resolution), fine.then_some(2 * r), "R = {r}");
            assert_eq!(double == full, !fine, "R = {r}");
        }
    }

    #[test]
    fn interruption_is_honoured() {
        let verts = vec![Vec3::new(0.0, 0.0, 1.0); 3];
        let tris = vec![[0u32, 1, 2]; 10_000];
        let ids = vec![0u32; 10_000];
        let mut h = Hemicube::new(8, 1);
        assert_eq!(
            h.render(&verts, &DrawList::flat(&tris, &ids), &ids, 1e-4, Resolution::Full, &|| true),
            Err(Interrupted)
        );
        // A check that fires on its first look only stops one face group; the shot is still
        // interrupted (half a row is no row).
        let looks = std::sync::atomic::AtomicUsize::new(0);
        let first_only = || looks.fetch_add(1, std::sync::atomic::Ordering::Relaxed) == 0;
        assert_eq!(
            h.render(&verts, &DrawList::flat(&tris, &ids), &ids, 1e-4, Resolution::Full, &first_only),
            Err(Interrupted)
        );
        assert!(looks.into_inner() >= 2, "the other group looked and went on");
    }
}
