//! Form factors against closed forms (docs/references.md §4).

use crate::common::*;
use glam::{DVec3, Vec3};
use hemirad::accel::DrawList;
use hemirad::analytic::{parallel_rectangles, perpendicular_rectangles, point_to_polygon};
use hemirad::formfactor::hemicube::HemicubeRows;
use hemirad::hemicube::Hemicube;
use hemirad::mesh::{ElementId, MeshSettings};
use hemirad::model::Model;
use hemirad::scene::Scene;
use hemirad::solver::SolverSettings;

/// Point-to-square form factor from one hemicube against Lambert's exact contour integral.
fn hemicube_point_to_square(r: usize, square: [Vec3; 4]) -> (f64, f64) {
    let mut h = Hemicube::new(r, 1);
    let tris = [[0u32, 1, 2], [0, 2, 3]];
    h.render(&square, &DrawList::flat(&tris, &[0, 0]), &[0, 0], 1e-5, hemirad::hemicube::Resolution::Full, &|| false)
        .unwrap();
    let mut f = [0.0];
    h.drain(|j, v| f[j] += v);
    let exact = point_to_polygon(DVec3::ZERO, DVec3::Z, &square.map(|v| v.as_dvec3()));
    (f[0], exact)
}

#[test]
fn single_hemicube_matches_exact_point_to_square() {
    // Unit squares placed so their edges do not line up with hemicube pixels: a parallel square at
    // height 1, shifted and turned 17° about the normal; a perpendicular square standing 0.5 from the
    // point, shifted sideways. (A square aligned with the pixel grid is matched exactly, because the
    // pixel weights are exact.)
    let turn = glam::Mat3::from_rotation_z(17f32.to_radians());
    let offset = Vec3::new(0.123, -0.071, 0.0);
    let parallel =
        [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)].map(|(x, y)| turn * Vec3::new(x, y, 1.0) + offset);
    let perpendicular = [(-0.5, 0.0), (-0.5, 1.0), (0.5, 1.0), (0.5, 0.0)].map(|(x, z)| Vec3::new(x + 0.137, 0.5, z));
    for (name, sq) in [("parallel", parallel), ("perpendicular", perpendicular)] {
        for (k, r) in [64, 128, 256, 512].into_iter().enumerate() {
            let (f, exact) = hemicube_point_to_square(r, sq);
            let rel = (f - exact) / exact;
            println!("{name:13} R = {r:3}: hemicube {f:.6}, exact {exact:.6}, error {:+.4} %", rel * 100.0);
            // Discretisation error falls with pixel size: allow 1 % at R = 64, shrinking as 1/R.
            assert!(rel.abs() < 0.01 * 64.0 / r as f64, "{name} R = {r}: {f} vs {exact}");
            let _ = k;
        }
    }
}

/// Σ_i A_i F_i→receiver / A_shooter over the shooter's elements: the area-to-area form factor the
/// hemicube method approximates.
fn area_form_factor(scene: &Scene, elements: usize, r: usize, shooter: u32, receiver: u32) -> f64 {
    let model = Model::of(scene, &MeshSettings::new(elements));
    let mesh = &model.mesh;
    let mut rows = HemicubeRows::new(&model, r);
    let mut sum = 0.0;
    let mut area = 0.0;
    for (i, e) in mesh.elements.iter().enumerate() {
        if e.surface != shooter {
            continue;
        }
        let (row, _) = rows.element_row(&model, ElementId(i as u32));
        let to_receiver: f64 =
            row.iter().filter(|(j, _)| mesh.elements[j.index()].surface == receiver).map(|(_, f)| f).sum();
        sum += e.area * to_receiver;
        area += e.area;
    }
    sum / area
}

fn plates(perpendicular: bool) -> Scene {
    let mut s = Scene::new();
    let m = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "shooter", m, DVec3::ZERO, DVec3::X, DVec3::Y);
    if perpendicular {
        // Standing on the shooter's edge y = 1, facing −y.
        add_quad(&mut s, "receiver", m, DVec3::new(0.0, 1.0, 0.0), DVec3::X, DVec3::Z);
    } else {
        add_quad(&mut s, "receiver", m, DVec3::new(0.0, 0.0, 1.0), DVec3::Y, DVec3::X);
    }
    s
}

#[test]
fn area_averaged_hemicubes_approach_howell() {
    let exact_par = parallel_rectangles(1.0, 1.0, 1.0);
    let exact_perp = perpendicular_rectangles(1.0, 1.0, 1.0);
    for r in [64, 128, 256, 512] {
        let par = area_form_factor(&plates(false), 1024, r, 0, 1);
        let perp = area_form_factor(&plates(true), 1024, r, 0, 1);
        let (ep, eq) = ((par - exact_par) / exact_par, (perp - exact_perp) / exact_perp);
        println!(
            "R = {r:3}, 512 shooter elements: parallel {par:.6} ({:+.3} %), perpendicular {perp:.6} ({:+.3} %)",
            ep * 100.0,
            eq * 100.0
        );
        // Measured at R = 64…512: parallel at most +0.059 %, perpendicular at most −0.015 %.
        assert!(ep.abs() < 0.0015, "parallel R = {r}: {par} vs {exact_par}");
        assert!(eq.abs() < 0.0004, "perpendicular R = {r}: {perp} vs {exact_perp}");
    }
}

#[test]
fn one_bounce_between_parallel_plates() {
    // Emitter E = π (radiance 1, ρ = 0) facing a receiver of ρ = 0.5: B₂ = ρ F₂₁ E exactly, and
    // nothing comes back (ρ₁ = 0).
    let mut s = Scene::new();
    let light = s.add_material(material(0.0, 1.0));
    let grey = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "light", light, DVec3::ZERO, DVec3::X, DVec3::Y);
    add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 0.0, 1.0), DVec3::Y, DVec3::X);
    let (model, b, stop, _, _) = solve(&s, 2048, SolverSettings { threshold: 1e-9, ..SolverSettings::default() });
    assert_eq!(stop, hemirad::solver::StopReason::Converged);
    let got = surface_mean(&model.mesh, &b, 1).r;
    let exact = 0.5 * parallel_rectangles(1.0, 1.0, 1.0) * std::f64::consts::PI;
    let rel = (got - exact) / exact;
    println!("parallel plates, one bounce: B = {got:.6}, exact {exact:.6} ({:+.3} %)", rel * 100.0);
    // Measured +0.013 %.
    assert!(rel.abs() < 0.00035, "{got} vs {exact}");
}
