//! What the hemicube draws: one triangle per shooting-patch triangle, not one per element.
//!
//! Two-level refinement ([`crate::mesh::refine`]) makes elements by bisecting each patch
//! triangle, so a patch triangle is the root of a binary tree whose leaves are its faces. The faces
//! are coplanar and tile the root exactly, so drawing the root and then asking, for each pixel the
//! root won, which leaf holds the pixel's point gives the same item buffer as drawing every face —
//! for one triangle setup instead of sixteen at the default patch size. The point is found by a few
//! line tests in the root's own coordinates `(u, v)` (`p = a + u (b − a) + v (c − a)`), where every
//! split line is exact: bisection midpoints are averages of dyadic coordinates.
//!
//! Each drawn tree is kept as a complete binary tree of height [`MAX_TREE_HEIGHT`] in implicit
//! (heap) order, shorter branches padded with lines every point passes: finding a point's leaf is
//! then a fixed number of steps with no pointer chasing and no data-dependent branch, so the CPU
//! overlaps the lookups of neighbouring pixels.
//!
//! Triangles that are not part of a recorded tree (unrefined input, clustered patches, trees deeper
//! than [`crate::mesh::refine::LOST`] allows) are drawn one by one, as single leaves.

use crate::mesh::refine::{Tri, LOST};
use crate::mesh::{Mesh, NO_ELEMENT};
use glam::DVec3;

/// Tallest tree drawn as one triangle (up to 2⁴ = 16 faces, the default patch): taller trees are
/// cut into subtrees, because every pixel a root wins pays one line test per level of its tree.
pub const MAX_TREE_HEIGHT: u8 = 4;

/// Internal nodes of a complete tree of [`MAX_TREE_HEIGHT`] (the 16th line is unused padding, so
/// that indices masked to 4 bits need no bounds check).
const HEAP_LINES: usize = 1 << MAX_TREE_HEIGHT;
const HEAP_LEAVES: usize = 1 << MAX_TREE_HEIGHT;

/// Flag of a node reference that is a leaf: the low bits are a face index.
const LEAF: u32 = 1 << 31;

/// A split of a tree node while the list is built: points with `line · (u, v, 1) ≥ 0` lie in
/// `child[0]`.
#[derive(Clone, Copy, Debug)]
struct Split {
    line: [f32; 3],
    child: [u32; 2],
}

/// One drawn tree as a complete binary tree in heap order: node `n`'s children are `2n + 1`
/// (`line · (u, v, 1) ≥ 0`) and `2n + 2`; after [`MAX_TREE_HEIGHT`] steps node `n` is leaf
/// `n − 15`.
#[derive(Clone, Copy, Debug)]
pub struct Tree {
    lines: [[f32; 3]; HEAP_LINES],
    /// Per leaf, its face's (front, back) elements ([`NO_ELEMENT`] for a side that does not radiate).
    leaves: [[u32; 2]; HEAP_LEAVES],
}

impl Tree {
    /// The leaf (0..16) holding the point whose homogeneous root coordinates are `(u w, v w, w)`,
    /// `w > 0`: the sign of `line · (u, v, 1)` is that of `line · (uw, vw, w)`, so a
    /// perspective-correct point needs no division.
    #[inline(always)]
    pub fn leaf(&self, uw: f32, vw: f32, w: f32) -> usize {
        let mut n = 0usize;
        for _ in 0..MAX_TREE_HEIGHT {
            let l = self.lines[n & (HEAP_LINES - 1)];
            let side = l[0] * uw + l[1] * vw + l[2] * w;
            n = 2 * n + 1 + usize::from(side < 0.0);
        }
        (n - (HEAP_LINES - 1)) & (HEAP_LEAVES - 1)
    }

    /// The element seen on `side` (0 front, 1 back) of leaf `leaf`, or [`NO_ELEMENT`].
    #[inline(always)]
    pub fn element(&self, leaf: usize, side: usize) -> u32 {
        self.leaves[leaf & (HEAP_LEAVES - 1)][side & 1]
    }
}

/// The triangles the hemicube draws and how a point of each maps to an element.
#[derive(Clone, Debug, Default)]
pub struct DrawList {
    /// Positions of the vertices the draw triangles use, metres.
    pub positions: Vec<DVec3>,
    /// Corners, indices into `positions`; counter-clockwise seen from the front like their faces.
    pub tris: Vec<[u32; 3]>,
    /// Per draw triangle, one face it holds (they are coplanar: its plane tells which side is seen).
    pub face: Vec<u32>,
    /// Per draw triangle, the index of its tree in `trees`, or [`NO_TREE`] when it is one face
    /// (`face`).
    pub tree: Vec<u32>,
    pub trees: Vec<Tree>,
    /// Per tree, the face of each leaf (padding repeats a face).
    pub tree_faces: Vec<[u32; HEAP_LEAVES]>,
    /// Per face, its (front, back) elements ([`NO_ELEMENT`] for a side that does not radiate).
    pub elements: Vec<[u32; 2]>,
}

/// [`DrawList::tree`] of a draw triangle that is a single face.
pub const NO_TREE: u32 = u32::MAX;

impl DrawList {
    /// Every triangle drawn on its own, triangle `k` standing for element `ids[k]` (front side only).
    pub fn flat(tris: &[[u32; 3]], ids: &[u32]) -> Self {
        DrawList {
            positions: Vec::new(),
            tris: tris.to_vec(),
            face: (0..tris.len() as u32).collect(),
            tree: vec![NO_TREE; tris.len()],
            trees: Vec::new(),
            tree_faces: Vec::new(),
            elements: ids.iter().map(|&e| [e, NO_ELEMENT]).collect(),
        }
    }

    /// The face of draw triangle `k` that holds the point `(u, v)` of its root.
    pub fn locate(&self, k: usize, u: f32, v: f32) -> u32 {
        match self.tree[k] {
            NO_TREE => self.face[k],
            t => self.tree_faces[t as usize][self.trees[t as usize].leaf(u, v, 1.0)],
        }
    }

    /// Builds the draw list of a mesh: one tree per refinement tag whose faces form a complete,
    /// consistent bisection tree (cut into subtrees no taller than [`MAX_TREE_HEIGHT`]), one leaf
    /// per face otherwise.
    pub fn build(mesh: &Mesh) -> Self {
        let (positions, tris) = (&mesh.positions, mesh.refinement());
        let max_height = MAX_TREE_HEIGHT;
        let mut list =
            DrawList { elements: mesh.faces.iter().map(|f| [f.front, f.back]).collect(), ..Default::default() };
        let mut nodes: Vec<Split> = Vec::new();
        let mut by_tag: Vec<(u32, u32)> = tris.iter().enumerate().map(|(f, t)| (t.tag, f as u32)).collect();
        by_tag.sort_unstable();
        let mut remap = vec![u32::MAX; positions.len()];
        let mut corners: Vec<[u32; 4]> = Vec::new();
        let mut height: Vec<u8> = Vec::new();
        let mut vertex = |list: &mut DrawList, v: u32| {
            if remap[v as usize] == u32::MAX {
                remap[v as usize] = list.positions.len() as u32;
                list.positions.push(positions[v as usize]);
            }
            remap[v as usize]
        };
        for group in by_tag.chunk_by(|a, b| a.0 == b.0) {
            let mut leaves: Vec<(u32, u8, u32)> =
                group.iter().map(|&(_, f)| (tris[f as usize].path, tris[f as usize].depth, f)).collect();
            let first = nodes.len();
            corners.resize(first, [0; 4]);
            height.resize(first, 0);
            let tree = if leaves.len() > 1 && leaves.iter().all(|l| l.1 != LOST) {
                grow(&mut nodes, &mut corners, &mut height, tris, &mut leaves, 0)
            } else {
                None
            };
            match tree {
                Some((root, v)) => {
                    let mut draw_roots = Vec::new();
                    cut(&nodes, &corners, &height, root, v, max_height, &mut draw_roots);
                    for (node, v) in draw_roots {
                        let c = v.map(|v| vertex(&mut list, v));
                        list.tris.push(c);
                        if node & LEAF != 0 {
                            list.face.push(node & !LEAF);
                            list.tree.push(NO_TREE);
                            continue;
                        }
                        place(&mut nodes, &corners, node, v, [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
                        let mut tree =
                            Tree { lines: [[0.0, 0.0, 1.0]; HEAP_LINES], leaves: [[NO_ELEMENT; 2]; HEAP_LEAVES] };
                        let mut leaf_faces = [0u32; HEAP_LEAVES];
                        fill_heap(&nodes, node, 0, 0, &mut tree.lines, &mut leaf_faces);
                        for (slot, &f) in tree.leaves.iter_mut().zip(&leaf_faces) {
                            *slot = list.elements[f as usize];
                        }
                        list.face.push(leaf_faces[0]);
                        list.tree.push(list.trees.len() as u32);
                        list.trees.push(tree);
                        list.tree_faces.push(leaf_faces);
                    }
                }
                None => {
                    nodes.truncate(first);
                    for &(_, f) in group {
                        let c = tris[f as usize].v.map(|v| vertex(&mut list, v));
                        list.tris.push(c);
                        list.face.push(f);
                        list.tree.push(NO_TREE);
                    }
                }
            }
        }
        list
    }
}

/// Rebuilds the subtree of the leaves whose paths agree below bit `level`; gives its node reference
/// and corners (in some rotation of their order), or `None` if the leaves are not the complete
/// output of bisecting one triangle. `corners[n]` keeps node `n`'s `[a, b, c, m]`.
fn grow(
    nodes: &mut Vec<Split>,
    corners: &mut Vec<[u32; 4]>,
    height: &mut Vec<u8>,
    tris: &[Tri],
    leaves: &mut [(u32, u8, u32)],
    level: u8,
) -> Option<(u32, [u32; 3])> {
    if let [(_, depth, face)] = leaves {
        return (*depth == level).then(|| (LEAF | *face, tris[*face as usize].v));
    }
    if level >= 31 || leaves.iter().any(|l| l.1 == level) {
        return None;
    }
    leaves.sort_unstable_by_key(|l| (l.0 >> level) & 1);
    let split = leaves.iter().position(|l| (l.0 >> level) & 1 == 1)?;
    if split == 0 {
        return None;
    }
    let (left, right) = leaves.split_at_mut(split);
    let (l, lv) = grow(nodes, corners, height, tris, left, level + 1)?;
    let (r, rv) = grow(nodes, corners, height, tris, right, level + 1)?;
    // Bisecting [a, b, c] at the midpoint m of (a, b) gives [a, m, c] and [m, b, c] (each possibly
    // rotated since): the edge m → c of the first is c → m in the second.
    let (m, c, a) = (0..3)
        .map(|i| (lv[i], lv[(i + 1) % 3], lv[(i + 2) % 3]))
        .find(|&(m, c, _)| (0..3).any(|j| rv[j] == c && rv[(j + 1) % 3] == m))?;
    let b = rv.into_iter().find(|&x| x != m && x != c)?;
    let h = |n: u32| if n & LEAF != 0 { 0 } else { height[n as usize] };
    height.push(h(l).max(h(r)) + 1);
    nodes.push(Split { line: [0.0; 3], child: [l, r] });
    corners.push([a, b, c, m]);
    Some(((nodes.len() - 1) as u32, [a, b, c]))
}

/// The subtrees of `node` (corners `v`) no taller than `max_height`, largest first: the triangles
/// to draw.
fn cut(
    nodes: &[Split],
    corners: &[[u32; 4]],
    height: &[u8],
    node: u32,
    v: [u32; 3],
    max_height: u8,
    out: &mut Vec<(u32, [u32; 3])>,
) {
    if node & LEAF != 0 || height[node as usize] <= max_height {
        out.push((node, v));
        return;
    }
    let [a, b, c, m] = corners[node as usize];
    let child = nodes[node as usize].child;
    cut(nodes, corners, height, child[0], [a, m, c], max_height, out);
    cut(nodes, corners, height, child[1], [m, b, c], max_height, out);
}

/// Writes the subtree at `node` into heap position `at` (depth `depth`) of a complete tree of
/// [`MAX_TREE_HEIGHT`]: a leaf above the bottom takes the whole heap subtree below it, its lines
/// `(0, 0, 1)` (every point with `w > 0` goes to the first child) and its leaves all this face.
fn fill_heap(
    nodes: &[Split],
    node: u32,
    at: usize,
    depth: u8,
    lines: &mut [[f32; 3]; HEAP_LINES],
    faces: &mut [u32; HEAP_LEAVES],
) {
    if depth == MAX_TREE_HEIGHT {
        faces[at + 1 - HEAP_LINES] = node & !LEAF;
        return;
    }
    let children = if node & LEAF != 0 {
        lines[at] = [0.0, 0.0, 1.0];
        [node, node]
    } else {
        let s = &nodes[node as usize];
        lines[at] = s.line;
        s.child
    };
    fill_heap(nodes, children[0], 2 * at + 1, depth + 1, lines, faces);
    fill_heap(nodes, children[1], 2 * at + 2, depth + 1, lines, faces);
}

/// Sets the split lines of the subtree at `node`, whose corners `verts` have root coordinates `uv`.
fn place(nodes: &mut [Split], corners: &[[u32; 4]], node: u32, verts: [u32; 3], uv: [[f64; 2]; 3]) {
    if node & LEAF != 0 {
        return;
    }
    let [a, b, c, m] = corners[node as usize];
    let at = |v: u32| verts.iter().position(|&x| x == v).map_or([0.0; 2], |i| uv[i]);
    let (ua, ub, uc) = (at(a), at(b), at(c));
    let um = [(ua[0] + ub[0]) * 0.5, (ua[1] + ub[1]) * 0.5];
    // The line through m and c, signed so that a (in child 0) is on its positive side.
    let d = [uc[0] - um[0], uc[1] - um[1]];
    let mut line = [-d[1], d[0], d[1] * um[0] - d[0] * um[1]];
    if line[0] * ua[0] + line[1] * ua[1] + line[2] < 0.0 {
        line = line.map(|x| -x);
    }
    let s = &mut nodes[node as usize];
    s.line = line.map(|x| x as f32);
    let child = s.child;
    place(nodes, corners, child[0], [a, m, c], [ua, um, uc]);
    place(nodes, corners, child[1], [m, b, c], [um, ub, uc]);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::MeshSettings;
    use crate::scene::default_scene as cornell;

    /// Every face's centroid, located through its draw triangle's tree, finds that face.
    #[test]
    fn trees_locate_every_face_of_the_cornell_box() {
        let scene = cornell();
        let mesh = Mesh::build(&scene, &MeshSettings::new(4000));
        let draw = &DrawList::build(&mesh);
        assert!(
            draw.tris.len() * 8 < mesh.faces.len(),
            "{} draw triangles for {} faces",
            draw.tris.len(),
            mesh.faces.len()
        );
        let mut seen = vec![false; mesh.faces.len()];
        for (k, t) in draw.tris.iter().enumerate() {
            let p = t.map(|v| draw.positions[v as usize]);
            let (e1, e2) = (p[1] - p[0], p[2] - p[0]);
            // Root coordinates of a point: solve p0 + u e1 + v e2 = q in the triangle's plane.
            let (a, b, c) = (e1.dot(e1), e1.dot(e2), e2.dot(e2));
            let det = a * c - b * b;
            let mut faces = match draw.tree[k] {
                NO_TREE => vec![draw.face[k]],
                t => draw.tree_faces[t as usize].to_vec(),
            };
            faces.dedup();
            for f in faces {
                let f = f as usize;
                let q = mesh.faces[f].v.map(|v| mesh.positions[v as usize]).iter().sum::<DVec3>() / 3.0 - p[0];
                let (d1, d2) = (q.dot(e1), q.dot(e2));
                let (u, v) = ((c * d1 - b * d2) / det, (a * d2 - b * d1) / det);
                assert_eq!(draw.locate(k, u as f32, v as f32), f as u32, "draw triangle {k}");
                // The same point in homogeneous form, at any positive weight.
                if draw.tree[k] != NO_TREE {
                    let tree = &draw.trees[draw.tree[k] as usize];
                    let w = 0.37f32;
                    let leaf = tree.leaf(u as f32 * w, v as f32 * w, w);
                    assert_eq!(draw.tree_faces[draw.tree[k] as usize][leaf], f as u32);
                    assert_eq!(tree.element(leaf, 0), mesh.faces[f].front);
                }
                assert!(!seen[f], "face {f} in two trees");
                seen[f] = true;
            }
        }
        assert!(seen.iter().all(|&s| s), "every face is drawn");
    }

    /// Without patches every face is drawn on its own.
    #[test]
    fn element_shooting_draws_every_face() {
        let scene = cornell();
        let mesh = Mesh::build(&scene, &MeshSettings { elements_per_patch: 1, ..MeshSettings::new(2000) });
        let draw = DrawList::build(&mesh);
        assert_eq!(draw.tris.len(), mesh.faces.len());
        assert!(draw.trees.is_empty());
    }
}
