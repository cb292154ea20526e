//! Exact form factors: the independent answers hemicube results are checked against.
//!
//! All in f64. References: docs/references.md §4 (Lambert's contour integral; Howell's catalogue C-11 and
//! C-14 as given there, with their check values in the tests below).

use glam::DVec3;
use std::f64::consts::PI;

/// Form factor from a differential area at `p` with unit normal `n` to a planar polygon, by Lambert's
/// contour integral (Nusselt analog):
///
/// `F = (1/2π) Σ_k γ_k · n·(R_k × R_{k+1}) / |R_k × R_{k+1}|`, `R_k = v_k − p`, `γ_k = ∠(R_k, R_{k+1})`.
///
/// The polygon must lie entirely on the positive side of the tangent plane (clip first) and be fully
/// visible; either winding is accepted (the absolute value is returned). Edges through `p` contribute
/// nothing (their cross product vanishes).
pub fn point_to_polygon(p: DVec3, n: DVec3, verts: &[DVec3]) -> f64 {
    let mut sum = 0.0;
    for k in 0..verts.len() {
        let a = verts[k] - p;
        let b = verts[(k + 1) % verts.len()] - p;
        let c = a.cross(b);
        let len = c.length();
        if len <= 1e-300 {
            continue;
        }
        let gamma = len.atan2(a.dot(b));
        sum += gamma * n.dot(c) / len;
    }
    (sum / (2.0 * PI)).abs()
}

/// Solid angle (sr) of triangle `t` seen from point `p` (Van Oosterom & Strackee 1983):
/// `tan(Ω/2) = |a·(b×c)| / (abc + (a·b)c + (a·c)b + (b·c)a)` with `a, b, c` the vectors to the
/// corners and `a, b, c` also their lengths.
pub fn triangle_solid_angle(p: DVec3, t: [DVec3; 3]) -> f64 {
    let (a, b, c) = (t[0] - p, t[1] - p, t[2] - p);
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let num = a.dot(b.cross(c)).abs();
    let den = la * lb * lc + a.dot(b) * lc + a.dot(c) * lb + b.dot(c) * la;
    2.0 * num.atan2(den)
}

/// Clips a polygon to the half-space `n·(x − p) ≥ 0` (Sutherland–Hodgman), so [`point_to_polygon`]
/// can be applied to polygons that straddle the tangent plane.
pub fn clip_to_hemisphere(p: DVec3, n: DVec3, verts: &[DVec3]) -> Vec<DVec3> {
    let d: Vec<f64> = verts.iter().map(|v| n.dot(*v - p)).collect();
    let mut out = Vec::with_capacity(verts.len() + 2);
    for k in 0..verts.len() {
        let j = (k + 1) % verts.len();
        if d[k] >= 0.0 {
            out.push(verts[k]);
        }
        if (d[k] >= 0.0) != (d[j] >= 0.0) {
            let t = d[k] / (d[k] - d[j]);
            out.push(verts[k] + (verts[j] - verts[k]) * t);
        }
    }
    out
}

/// Parallel, coaxial, equal rectangles `a × b` at distance `c` (Howell C-11).
pub fn parallel_rectangles(a: f64, b: f64, c: f64) -> f64 {
    let x = a / c;
    let y = b / c;
    let (x2, y2) = (x * x, y * y);
    2.0 / (PI * x * y)
        * ((((1.0 + x2) * (1.0 + y2)) / (1.0 + x2 + y2)).sqrt().ln()
            + x * (1.0 + y2).sqrt() * (x / (1.0 + y2).sqrt()).atan()
            + y * (1.0 + x2).sqrt() * (y / (1.0 + x2).sqrt()).atan()
            - x * x.atan()
            - y * y.atan())
}

/// Perpendicular rectangles sharing an edge of length `l`: from the one extending `w` from the edge
/// to the one extending `h` (Howell C-14).
pub fn perpendicular_rectangles(l: f64, w: f64, h: f64) -> f64 {
    let ww = w / l;
    let hh = h / l;
    let (w2, h2) = (ww * ww, hh * hh);
    let s = (h2 + w2).sqrt();
    let log_term = ((1.0 + w2) * (1.0 + h2) / (1.0 + w2 + h2)).ln()
        + w2 * (w2 * (1.0 + w2 + h2) / ((1.0 + w2) * (w2 + h2))).ln()
        + h2 * (h2 * (1.0 + w2 + h2) / ((1.0 + h2) * (w2 + h2))).ln();
    1.0 / (PI * ww) * (ww * (1.0 / ww).atan() + hh * (1.0 / hh).atan() - s * (1.0 / s).atan() + 0.25 * log_term)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(z: f64) -> Vec<DVec3> {
        vec![DVec3::new(-0.5, -0.5, z), DVec3::new(0.5, -0.5, z), DVec3::new(0.5, 0.5, z), DVec3::new(-0.5, 0.5, z)]
    }

    #[test]
    fn howell_check_values() {
        // docs/references.md §4.1 and §4.2 [computed there].
        for (c, f) in [(0.1, 0.826995), (0.5, 0.415253), (1.0, 0.199825), (2.0, 0.068590), (5.0, 0.012404)] {
            assert!((parallel_rectangles(1.0, 1.0, c) - f).abs() < 1e-6, "c = {c}");
        }
        assert!((parallel_rectangles(1.0, 1.5, 0.5) - 0.4756).abs() < 1e-4);
        assert!((perpendicular_rectangles(1.0, 1.0, 1.0) - 0.200044).abs() < 1e-6);
        assert!((perpendicular_rectangles(1.0, 1.0, 2.0) - 0.232853).abs() < 1e-6);
        assert!((perpendicular_rectangles(1.0, 2.0, 1.0) - 0.116426).abs() < 1e-6);
        // A cube face sees the opposite face and four neighbours: everything.
        let total = parallel_rectangles(1.0, 1.0, 1.0) + 4.0 * perpendicular_rectangles(1.0, 1.0, 1.0);
        assert!((total - 1.0).abs() < 1e-6);
    }

    #[test]
    fn point_to_polygon_limits() {
        // A huge square just above the point fills the hemisphere.
        let big: Vec<DVec3> = square(1e-4).iter().map(|v| DVec3::new(v.x * 1e4, v.y * 1e4, v.z)).collect();
        assert!((point_to_polygon(DVec3::ZERO, DVec3::Z, &big) - 1.0).abs() < 1e-6);
        // Winding does not matter.
        let mut rev = square(1.0);
        rev.reverse();
        let f = point_to_polygon(DVec3::ZERO, DVec3::Z, &square(1.0));
        assert!((f - point_to_polygon(DVec3::ZERO, DVec3::Z, &rev)).abs() < 1e-15);
        // Centre of a unit square to a parallel unit square at distance 1, closed form:
        // 4 × G(0.5, 0.5) with the corner function of docs/references.md §1.2 scaled to height 1.
        let g = |x: f64, y: f64| {
            (x / (1.0 + x * x).sqrt() * (y / (1.0 + x * x).sqrt()).atan()
                + y / (1.0 + y * y).sqrt() * (x / (1.0 + y * y).sqrt()).atan())
                / (2.0 * PI)
        };
        assert!((f - 4.0 * g(0.5, 0.5)).abs() < 1e-12, "{f}");
    }

    #[test]
    fn solid_angles_of_triangles() {
        // The two triangles of a face of a cube seen from its centre: 4π/6 together.
        let q = [
            DVec3::new(-1.0, -1.0, 1.0),
            DVec3::new(1.0, -1.0, 1.0),
            DVec3::new(1.0, 1.0, 1.0),
            DVec3::new(-1.0, 1.0, 1.0),
        ];
        let s = triangle_solid_angle(DVec3::ZERO, [q[0], q[1], q[2]])
            + triangle_solid_angle(DVec3::ZERO, [q[0], q[2], q[3]]);
        assert!((s - 4.0 * PI / 6.0).abs() < 1e-12, "{s}");
        // Far away: area × cos / r².
        let far = triangle_solid_angle(DVec3::new(0.0, 0.0, -100.0), [DVec3::ZERO, DVec3::X, DVec3::Y]);
        assert!((far / (0.5 / 1e4) - 1.0).abs() < 1e-3);
    }

    #[test]
    fn clipping_keeps_the_upper_part() {
        let wall = vec![
            DVec3::new(-1.0, 1.0, -1.0),
            DVec3::new(1.0, 1.0, -1.0),
            DVec3::new(1.0, 1.0, 1.0),
            DVec3::new(-1.0, 1.0, 1.0),
        ];
        let c = clip_to_hemisphere(DVec3::ZERO, DVec3::Z, &wall);
        assert_eq!(c.len(), 4);
        assert!(c.iter().all(|v| v.z >= 0.0));
        // Top face (z = 1 plane, half-width 1) carries 0.554126 of the hemisphere (docs/references.md §1.2).
        let top = [
            DVec3::new(-1.0, -1.0, 1.0),
            DVec3::new(1.0, -1.0, 1.0),
            DVec3::new(1.0, 1.0, 1.0),
            DVec3::new(-1.0, 1.0, 1.0),
        ];
        assert!((point_to_polygon(DVec3::ZERO, DVec3::Z, &top) - 0.554126).abs() < 1e-6);
        assert!((point_to_polygon(DVec3::ZERO, DVec3::Z, &c) - 0.111468).abs() < 1e-6);
    }
}
