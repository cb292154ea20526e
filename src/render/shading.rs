//! Display reconstruction: vertex values for Gouraud shading from one value per element.
//!
//! The solver leaves one radiosity per element (its area mean); the picture interpolates values at
//! the corners of each element. [`Shading`] holds what that needs of the mesh's topology (which
//! live elements share each smoothing group, which groups lie on a surface boundary), found once
//! per mesh, and turns element values into corner values.

use crate::color::{Radiosity, Rgb};
use crate::mesh::Mesh;
use rayon::prelude::*;

/// The display topology of one mesh and its buried flags (see the module docs).
#[derive(Clone, Debug)]
pub struct Shading {
    topology: Neighbourhood,
    /// Per element: buried (left out of smoothing, never shown).
    buried: Vec<bool>,
}

impl Shading {
    /// `buried` holds one flag per element ([`crate::accel::Accel::buried`]).
    pub fn new(mesh: &Mesh, buried: &[bool]) -> Shading {
        Shading { topology: Neighbourhood::of(mesh, buried), buried: buried.to_vec() }
    }

    /// Vertex display values for Gouraud shading, by group: a linear reconstruction per element,
    /// evaluated at its corners and averaged.
    ///
    /// Element `e` holds one value `B_e` (W/m², per RGB channel), the mean over its area, which is
    /// the value at its centroid `c_e` for radiosity linear across it. Its gradient `∇B_e` in the
    /// element's plane is fitted by least squares to the elements that share one of its smoothing
    /// groups (about a dozen), each weighted by A_n/|c_n − c_e|²; the corner estimate
    /// `B_e + ∇B_e·(v − c_e)` is limited to the range of the values it was fitted to (Barth &
    /// Jespersen 1989: no new extremes, so a shadow edge does not ring) except on the surface's
    /// boundary, where extrapolating past every centroid is the point (there by at most the range's
    /// width beyond either end); a vertex takes the mean of its elements' estimates weighted by
    /// A_e/|v − c_e|, clamped at zero. The areas are there for slivers (a cut a hair's breadth from
    /// another): a sliver's centroid sits next to its vertices and its value is noisy (it catches
    /// few hemicube pixels), and by distance alone it outweighed its neighbours a hundredfold and
    /// drew a dark streak along the cut. Any positive weights keep the estimate exact for linear
    /// radiosity.
    ///
    /// Radiosity linear over a surface comes out exact at every vertex — on its boundary too, and
    /// on graded meshes. A plain mean of the element values does not: at a boundary vertex it shows
    /// the value half an element inside (a room's edges, where direct light falls to zero, come
    /// out too bright), and next to a big element it shows that element's far-away centroid value.
    /// Measured on the Cornell box (`hemirad render --width 256 --height 256`, off the light, mean
    /// of seeds 0–2, against the boundary-only extrapolation it replaced): 16 882 elements 1.62 →
    /// 1.50 %, 4 246 elements 3.05 → 2.57 % (README, accuracy).
    /// Buried elements do not count (a vertex on the rim of a block's footprint takes the value of
    /// the floor outside it); elements with fewer than two neighbours in general position keep
    /// their constant value.
    pub fn corner_values(&self, mesh: &Mesh, values: &[Radiosity]) -> Vec<Radiosity> {
        let nb = &self.topology;
        let live = |e: usize| !self.buried[e];
        // Each element's three corner estimates and weights, in parallel (a snapshot of a
        // million-element mesh renders this every time).
        let estimates: Vec<[(Rgb, f64); 3]> = (0..mesh.elements.len())
            .into_par_iter()
            .map_init(Vec::new, |near: &mut Vec<u32>, e| {
                if !live(e) {
                    return [(Rgb::ZERO, 0.0); 3];
                }
                let el = &mesh.elements[e];
                near.clear();
                for k in 0..3 {
                    near.extend(nb.members(mesh.corner_group[3 * e + k]).iter().filter(|&&m| m as usize != e));
                }
                near.sort_unstable();
                near.dedup();
                let (t1, t2) = el.normal.any_orthonormal_pair();
                let (mut a11, mut a12, mut a22) = (0.0, 0.0, 0.0);
                let (mut b1, mut b2) = (Rgb::ZERO, Rgb::ZERO);
                let (mut lo, mut hi) = (values[e].0, values[e].0);
                for &m in near.iter() {
                    let d = mesh.elements[m as usize].centroid - el.centroid;
                    let (x, y) = (d.dot(t1), d.dot(t2));
                    let w = mesh.elements[m as usize].area / (x * x + y * y).max(1e-300);
                    let db = values[m as usize].0 - values[e].0;
                    a11 += w * x * x;
                    a12 += w * x * y;
                    a22 += w * y * y;
                    b1 += db * (w * x);
                    b2 += db * (w * y);
                    lo = lo.zip(values[m as usize].0, f64::min);
                    hi = hi.zip(values[m as usize].0, f64::max);
                }
                let det = a11 * a22 - a12 * a12;
                let (g1, g2) = if near.len() >= 2 && det > 1e-9 * (a11 + a22) * (a11 + a22) {
                    ((b1 * a22 - b2 * a12) / det, (b2 * a11 - b1 * a12) / det)
                } else {
                    (Rgb::ZERO, Rgb::ZERO)
                };
                let corners = mesh.faces[el.face as usize].v.map(|v| mesh.positions[v as usize]);
                [0, 1, 2].map(|k| {
                    let d = corners[k] - el.centroid;
                    let mut est = values[e].0 + g1 * d.dot(t1) + g2 * d.dot(t2);
                    if nb.boundary[mesh.corner_group[3 * e + k] as usize] {
                        // Past the last centroid by at most the fitted values' spread: a sliver's
                        // gradient (a cut a hair's breadth from an edge) cannot blow the corner up.
                        let span = hi - lo;
                        est = est.zip(lo - span, f64::max).zip(hi + span, f64::min);
                    } else {
                        est = est.zip(lo, f64::max).zip(hi, f64::min);
                    }
                    (est, el.area / d.length().max(1e-300))
                })
            })
            .collect();
        let mut sum = vec![Rgb::ZERO; mesh.group_count];
        let mut weight = vec![0.0f64; mesh.group_count];
        for (e, corner) in estimates.iter().enumerate() {
            for (k, &(est, w)) in corner.iter().enumerate() {
                let g = mesh.corner_group[3 * e + k] as usize;
                sum[g] += est * w;
                weight[g] += w;
            }
        }
        sum.iter()
            .zip(&weight)
            .map(|(&s, &w)| Radiosity(if w > 0.0 { (s / w).map(|c| c.max(0.0)) } else { Rgb::ZERO }))
            .collect()
    }
}

/// Which live elements touch each smoothing group (CSR), and which groups lie on their surface's
/// boundary: what [`Shading::corner_values`] needs of the topology, found once per mesh.
#[derive(Clone, Debug, Default)]
struct Neighbourhood {
    start: Vec<u32>,
    members: Vec<u32>,
    /// An edge, as its two corner groups, seen by one live element only: its groups are on the
    /// boundary, where the estimate extrapolates beyond every fitted centroid, which the limiter
    /// must allow.
    boundary: Vec<bool>,
}

impl Neighbourhood {
    fn of(mesh: &Mesh, buried: &[bool]) -> Self {
        let live = |e: &usize| !buried[*e];
        let groups = |e: usize| [0, 1, 2].map(|k| mesh.corner_group[3 * e + k]);
        let mut start = vec![0u32; mesh.group_count + 1];
        for e in (0..mesh.elements.len()).filter(live) {
            for g in groups(e) {
                start[g as usize + 1] += 1;
            }
        }
        for g in 0..mesh.group_count {
            start[g + 1] += start[g];
        }
        let mut fill = start.clone();
        let mut members = vec![0u32; start[mesh.group_count] as usize];
        let mut edges: Vec<u64> = Vec::new();
        for e in (0..mesh.elements.len()).filter(live) {
            let g = groups(e);
            for k in 0..3 {
                members[fill[g[k] as usize] as usize] = e as u32;
                fill[g[k] as usize] += 1;
                let (a, b) = (g[k].min(g[(k + 1) % 3]), g[k].max(g[(k + 1) % 3]));
                edges.push((u64::from(a) << 32) | u64::from(b));
            }
        }
        edges.par_sort_unstable();
        let mut boundary = vec![false; mesh.group_count];
        for run in edges.chunk_by(|a, b| a == b) {
            if run.len() == 1 {
                boundary[(run[0] >> 32) as usize] = true;
                boundary[(run[0] & u64::from(u32::MAX)) as usize] = true;
            }
        }
        Neighbourhood { start, members, boundary }
    }

    fn members(&self, group: u32) -> &[u32] {
        &self.members[self.start[group as usize] as usize..self.start[group as usize + 1] as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::quad_scene;
    use crate::mesh::MeshSettings;
    use glam::DVec3;

    /// The plain inverse-distance weighted mean of the element values at each group: what Gouraud
    /// shading of element means usually shows, the baseline [`Shading::corner_values`] improves on.
    fn plain_means(m: &Mesh, values: &[Rgb]) -> Vec<Rgb> {
        let mut sum = vec![Rgb::ZERO; m.group_count];
        let mut weight = vec![0.0f64; m.group_count];
        for (e, el) in m.elements.iter().enumerate() {
            for k in 0..3 {
                let g = m.corner_group[3 * e + k] as usize;
                let w = 1.0 / m.positions[m.faces[el.face as usize].v[k] as usize].distance(el.centroid);
                sum[g] += values[e] * w;
                weight[g] += w;
            }
        }
        sum.iter().zip(&weight).map(|(&s, &w)| s / w).collect()
    }

    /// Radiosity linear over the surface (element values are its centroid values, their means):
    /// the reconstruction is exact at every vertex, boundary and corners included, where plain
    /// means sit half an element inside, on a square 1 mm, 1 m or 1 km wide (the fit's
    /// conditioning test is relative, so a small scene keeps its gradients). A step (a hard
    /// shadow) rings nowhere inside the surface, and a steep fall to an edge cannot extrapolate
    /// below zero.
    #[test]
    fn corner_values_reconstruct_linear_light_exactly() {
        for side in [1e-3f32, 1.0, 1e3] {
            let mut s = crate::scene::Scene::new();
            let material = crate::formfactor::tests::grey(&mut s);
            crate::formfactor::tests::grid(
                &mut s,
                material,
                glam::Vec3::ZERO,
                (glam::Vec3::X * side, 1),
                (glam::Vec3::Y * side, 1),
            );
            let m = Mesh::build(&s, &MeshSettings::new(400));
            let side = f64::from(side);
            let f = |p: DVec3| Rgb::splat(1.0 + 3.0 * p.x / side + 0.5 * p.y / side);
            let values: Vec<Rgb> = m.elements.iter().map(|e| f(e.centroid)).collect();
            let b: Vec<Radiosity> = values.iter().map(|&x| Radiosity(x)).collect();
            let linear = Shading::new(&m, &vec![false; m.elements.len()]).corner_values(&m, &b);
            let mean = plain_means(&m, &values);
            let (mut worst_mean, mut worst_linear) = (0.0f64, 0.0f64);
            for (e, el) in m.elements.iter().enumerate() {
                for k in 0..3 {
                    let p = m.positions[m.faces[el.face as usize].v[k] as usize];
                    let g = m.corner_group[3 * e + k] as usize;
                    worst_mean = worst_mean.max((mean[g].r - f(p).r).abs());
                    worst_linear = worst_linear.max((linear[g].0.r - f(p).r).abs());
                }
            }
            assert!(worst_mean > 0.05, "side {side}: {worst_mean}");
            assert!(worst_linear < 1e-9, "side {side}: {worst_linear}");
        }

        let m = Mesh::build(&quad_scene(false), &MeshSettings::new(400));
        let shading = Shading::new(&m, &vec![false; m.elements.len()]);
        let corner_values = |v: &[Rgb]| -> Vec<Rgb> {
            let b: Vec<Radiosity> = v.iter().map(|&x| Radiosity(x)).collect();
            shading.corner_values(&m, &b).into_iter().map(|x| x.0).collect()
        };
        let step: Vec<Rgb> =
            m.elements.iter().map(|e| Rgb::splat(if e.centroid.x < 0.43 { 1.0 } else { 5.0 })).collect();
        let shown = corner_values(&step);
        for (e, el) in m.elements.iter().enumerate() {
            for k in 0..3 {
                let p = m.positions[m.faces[el.face as usize].v[k] as usize];
                let inside = p.x > 1e-9 && p.x < 1.0 - 1e-9 && p.y > 1e-9 && p.y < 1.0 - 1e-9;
                let v = shown[m.corner_group[3 * e + k] as usize].r;
                assert!(!inside || (1.0 - 1e-9..=5.0 + 1e-9).contains(&v), "ringing: {v} at {p}");
            }
        }
        let steep: Vec<Rgb> = m.elements.iter().map(|e| Rgb::splat((e.centroid.x - 0.1).max(0.0) * 10.0)).collect();
        assert!(corner_values(&steep).iter().all(|v| v.r >= 0.0 && v.is_finite()));
    }
    /// Three triangles in a row, the middle one sharing a vertex with each of the others and the
    /// three centroids on one line, exactly or to within 1e-5 rad, along a diagonal of the
    /// element's tangent frame (where the fit's two diagonal terms are equal): the middle one's
    /// neighbours fix no gradient across that line, so it keeps its own value, which its apex (no
    /// other element's corner) shows exactly. The values are not linear along the line, so a
    /// gradient fitted to them anyway would be mostly noise across it.
    #[test]
    fn an_element_whose_neighbours_lie_on_a_line_keeps_its_value() {
        let (t1, t2) = glam::DVec3::Z.any_orthonormal_pair();
        let (along, across) = ((t1 + t2) / 2f64.sqrt(), (t2 - t1) / 2f64.sqrt());
        for tilt in [0.0, 4.5e-5] {
            let mut s = crate::scene::Scene::new();
            let m = crate::formfactor::tests::grey(&mut s);
            let p = [(0.0, 0.0), (1.0, 0.0), (0.5, 1.0), (-2.0, 0.0), (-1.0, 1.0), (3.0, 0.0), (2.0, 1.0 + tilt)];
            let p = p.iter().map(|&(x, y)| (along * x + across * y).as_vec3()).collect();
            s.add_surface("row", m, p, vec![[0, 1, 2], [3, 0, 4], [1, 5, 6]]).expect("in-range indices");
            let mesh = Mesh::build(&s, &MeshSettings::new(2));
            assert_eq!(mesh.elements.len(), 3, "the input's own triangles");
            assert!(mesh.elements.iter().all(|e| e.normal.dot(DVec3::Z) > 0.999_999));
            let at = |e: &crate::mesh::Element| e.centroid.dot(along);
            let value = |x: f64| Rgb::splat([1.0, 2.0, 5.0][usize::from(x > -0.5) + usize::from(x > 1.5)]);
            let values: Vec<Radiosity> = mesh.elements.iter().map(|e| Radiosity(value(at(e)))).collect();
            let shown = Shading::new(&mesh, &[false; 3]).corner_values(&mesh, &values);
            assert!(shown.iter().all(|v| v.0.is_finite()));
            let (e, el) = mesh.elements.iter().enumerate().find(|(_, e)| at(e).abs() < 1.0).expect("the middle one");
            let apex = (0..3)
                .find(|&k| mesh.positions[mesh.faces[el.face as usize].v[k] as usize].dot(across) > 0.5)
                .expect("apex");
            let apex_value = shown[mesh.corner_group[3 * e + apex] as usize].0;
            assert!((apex_value.r - 2.0).abs() < 1e-9, "tilt {tilt}: apex {apex_value:?}");
            // No element here has a gradient (the outer two have one neighbour each), so the
            // vertex the middle one shares with the left one shows their values weighted by area
            // over distance from centroid to vertex.
            let shared = (0..3)
                .find(|&k| mesh.positions[mesh.faces[el.face as usize].v[k] as usize].length() < 1e-6)
                .expect("the vertex at the origin");
            let (left, _) = mesh.elements.iter().enumerate().find(|(_, e)| at(e) < -0.5).expect("the left one");
            let weight = |j: usize| mesh.elements[j].area / mesh.elements[j].centroid.length();
            let want = (weight(e) * 2.0 + weight(left)) / (weight(e) + weight(left));
            let got = shown[mesh.corner_group[3 * e + shared] as usize].0.r;
            assert!((got - want).abs() < 1e-9, "tilt {tilt}: shared vertex {got} against {want}");
        }
    }
}
