//! Rows from one hemicube at a point of the shooting patch (Cohen & Greenberg 1985): the five item
//! buffers of [`crate::hemicube::Hemicube`] over the model's draw list, seen from the shot's point
//! in a frame turned by the shot's angle about its normal.

use super::{Coverage, PatchShot, Resolution, Row, RowSource, EYE_LIFT};
use crate::accel::DrawList;
use crate::cancel::{Interrupt, Interrupted};
use crate::hemicube::{Hemicube, OCCLUDER};
use crate::mesh::{ElementId, Mesh, NO_ELEMENT};
use crate::model::Model;
use glam::{DVec3, Vec3};

/// Geometry nearer than this fraction of the shooter's size along a face's axis is clipped; it must
/// be far below any element size so contacts do not leak.
const NEAR_FRACTION: f64 = 1e-3;

/// Where a hemicube looks from: a point of a surface with unit normal `normal`, the shooter's size
/// (√area, m: it scales the eye's lift off the surface and the near plane), and the frame's turn
/// about the normal (radians).
#[derive(Clone, Copy, Debug)]
pub struct Eye {
    pub point: DVec3,
    pub normal: DVec3,
    pub size: f64,
    pub turn: f64,
}

/// What [`Hemicube::render`] takes for an eye at `eye` with orthonormal frame `frame` (x, y, and
/// the normal): the draw list's vertices in that frame into `local`, and into `sides` the side of
/// each draw triangle the eye sees (0 front, 1 back, or [`OCCLUDER`] for a single-sided back).
pub(crate) fn view(mesh: &Mesh, draw: &DrawList, eye: DVec3, frame: [DVec3; 3], local: &mut [Vec3], sides: &mut [u32]) {
    let [tx, ty, n] = frame;
    for (l, p) in local.iter_mut().zip(&draw.positions) {
        let d: DVec3 = *p - eye;
        *l = Vec3::new(d.dot(tx) as f32, d.dot(ty) as f32, d.dot(n) as f32);
    }
    // A draw triangle's faces are coplanar: one of them tells which side the eye sees.
    for (side, &f) in sides.iter_mut().zip(&draw.face) {
        let f = &mesh.faces[f as usize];
        *side = if f.normal.dot(eye) - f.offset > 0.0 {
            0
        } else if f.back == NO_ELEMENT {
            OCCLUDER
        } else {
            1
        };
    }
}

/// The hemicube and its per-shot scratch: the draw list's vertices in the shooter's frame, and the
/// side of each draw triangle the eye sees.
pub struct HemicubeRows {
    hemicube: Hemicube,
    local: Vec<Vec3>,
    sides: Vec<u32>,
}

impl HemicubeRows {
    /// Hemicubes of `resolution` (even, ≥ 2) for `model`.
    pub fn new(model: &Model, resolution: usize) -> Self {
        let draw = &model.accel.draw;
        HemicubeRows {
            hemicube: Hemicube::new(resolution, model.mesh.elements.len()),
            local: vec![Vec3::ZERO; draw.positions.len()],
            sides: vec![0; draw.tris.len()],
        }
    }

    /// Renders the hemicube at `eye`; the row is left in the hemicube, to be read with
    /// [`Self::drain_into`].
    pub fn render(
        &mut self,
        model: &Model,
        eye: &Eye,
        resolution: Resolution,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        let (mesh, draw) = (&model.mesh, &model.accel.draw);
        let Eye { point, normal, size, turn } = *eye;
        let eye = point + normal * (EYE_LIFT * size);
        let (ux, uy) = normal.any_orthonormal_pair();
        let (sin, cos) = turn.sin_cos();
        let (tx, ty) = (ux * cos + uy * sin, uy * cos - ux * sin);
        view(mesh, draw, eye, [tx, ty, normal], &mut self.local, &mut self.sides);
        let near = (NEAR_FRACTION * size) as f32;
        self.hemicube.render(&self.local, draw, &self.sides, near, resolution, interrupted)
    }

    /// Replaces `row` with the last rendered row, in element order.
    pub fn drain_into(&mut self, row: &mut Row) {
        row.clear();
        self.hemicube.drain(|j, f| row.push((ElementId(j as u32), f)));
    }

    /// The form factors from the centroid of element `e` to every element it sees (one hemicube
    /// in a fixed frame, at full resolution), sorted by element: for tests and comparisons.
    pub fn element_row(&mut self, model: &Model, e: ElementId) -> (Row, Coverage) {
        let el = model.mesh.elements[e.index()];
        // Never interrupted, so never an error.
        let eye = Eye { point: el.centroid, normal: el.normal, size: el.area.sqrt(), turn: 0.0 };
        let cov = self.render(model, &eye, Resolution::Full, &crate::cancel::never).unwrap_or_default();
        let mut row = Row::new();
        self.drain_into(&mut row);
        (row, cov)
    }
}

impl RowSource<PatchShot<'_>> for HemicubeRows {
    fn fill(
        &mut self,
        model: &Model,
        shot: &PatchShot<'_>,
        row: &mut Row,
        interrupted: Interrupt<'_>,
    ) -> Result<Coverage, Interrupted> {
        let size = model.mesh.patches[shot.patch.index()].area.sqrt();
        let eye = Eye { point: shot.point, normal: shot.normal, size, turn: shot.turn };
        row.clear();
        let cov = self.render(model, &eye, shot.resolution, interrupted)?;
        self.drain_into(row);
        Ok(cov)
    }
}
