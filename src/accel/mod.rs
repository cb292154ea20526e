//! The acceleration stage: what shooting needs of a mesh, built once after meshing.
//!
//! The mesh is geometry; this stage derives from it everything the form-factor row sources and the
//! solver look things up in, so that none of it is half-built or filled in later:
//!
//! * [`Visibility`] — a BVH over the mesh's faces for shadow rays (near field, ray-cast rows,
//!   point lights, burial);
//! * [`DrawList`] — what the hemicube rasterises (each shooting patch's bisection tree as one
//!   triangle);
//! * [`NearGrid`] — element centroids in a uniform grid, to find a shooter's near field without a
//!   scan;
//! * the buried flags — elements inside a solid or under a cover, which receive nothing and are
//!   left out of display smoothing.

pub mod draw;
pub mod visibility;

pub use draw::DrawList;
pub use visibility::Visibility;

use crate::cancel::{Interrupt, Interrupted};
use crate::mesh::{ElementId, Mesh};
use glam::DVec3;
use std::collections::HashMap;

/// Everything built from a mesh for shooting (see the module docs).
pub struct Accel {
    pub visibility: Visibility,
    pub draw: DrawList,
    pub near: NearGrid,
    /// Per element: inside a solid or under a cover ([`visibility::buried_elements`]).
    buried: Vec<bool>,
}

impl Accel {
    /// Builds the stage for `mesh`; `interrupted` is polled while the slow parts run.
    pub fn build(mesh: &Mesh, interrupted: Interrupt<'_>) -> Result<Accel, Interrupted> {
        let visibility = Visibility::new(mesh);
        if interrupted() {
            return Err(Interrupted);
        }
        let buried = visibility::buried_elements(mesh, &visibility, interrupted).ok_or(Interrupted)?;
        let draw = DrawList::build(mesh);
        if interrupted() {
            return Err(Interrupted);
        }
        let near = NearGrid::new(mesh);
        Ok(Accel { visibility, draw, near, buried })
    }

    /// Whether element `e` is buried: it receives nothing, and display smoothing leaves it out.
    #[inline]
    pub fn is_buried(&self, e: ElementId) -> bool {
        self.buried[e.index()]
    }

    /// The buried flag of every element, in element order.
    pub fn buried(&self) -> &[bool] {
        &self.buried
    }
}

/// A uniform grid over element centroids, to find the elements near a point without a scan.
pub struct NearGrid {
    cell: f64,
    cells: HashMap<(i64, i64, i64), Vec<u32>>,
}

impl NearGrid {
    /// Cells about two shooting patches across (the hybrid near field's reach), so that a near-field
    /// query touches a few dozen cells. The cell size changes only the cost of a query, never its
    /// answer.
    fn new(mesh: &Mesh) -> Self {
        let patch = mesh.patches.iter().map(|p| p.area.sqrt()).fold(0.0, f64::max);
        let cell = (2.0 * patch).max(mesh.extent * 1e-6).max(1e-12);
        let mut cells: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
        for (j, e) in mesh.elements.iter().enumerate() {
            cells.entry(Self::key(e.centroid, cell)).or_default().push(j as u32);
        }
        NearGrid { cell, cells }
    }

    fn key(p: DVec3, cell: f64) -> (i64, i64, i64) {
        ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64, (p.z / cell).floor() as i64)
    }

    /// Elements whose centroids may lie within `radius` of `p` (whole cells), in element order.
    pub fn query(&self, p: DVec3, radius: f64) -> Vec<ElementId> {
        let (lo, hi) = (Self::key(p - DVec3::splat(radius), self.cell), Self::key(p + DVec3::splat(radius), self.cell));
        let mut out: Vec<u32> = Vec::new();
        // A huge radius (one very large element) degenerates to every cell.
        let span = (hi.0 - lo.0 + 1).saturating_mul(hi.1 - lo.1 + 1).saturating_mul(hi.2 - lo.2 + 1);
        if span > self.cells.len() as i64 {
            out = self.cells.values().flatten().copied().collect();
        } else {
            for x in lo.0..=hi.0 {
                for y in lo.1..=hi.1 {
                    for z in lo.2..=hi.2 {
                        if let Some(v) = self.cells.get(&(x, y, z)) {
                            out.extend_from_slice(v);
                        }
                    }
                }
            }
        }
        out.sort_unstable();
        out.into_iter().map(ElementId).collect()
    }
}
