//! Accuracy at the default settings, against closed forms and twin scenes.

use crate::common::*;
use glam::DVec3;
use hemirad::analytic::{parallel_rectangles, perpendicular_rectangles};
use hemirad::cancel::CancelToken;
use hemirad::pipeline::{self, Solved};
use hemirad::scene::Scene;
use hemirad::settings::{Caps, Settings};

/// Two unit plates: an emitter (E = 1 W/m², ρ = 0) and a grey receiver (ρ = 0.5) facing it 1 m
/// away, or standing on its edge. Surface 0 is the emitter, 1 the receiver.
fn plates(perpendicular: bool) -> Scene {
    let mut s = Scene::new();
    let light = s.add_material(material(0.0, 1.0 / std::f64::consts::PI));
    let grey = s.add_material(material(0.5, 0.0));
    add_quad(&mut s, "emitter", light, DVec3::ZERO, DVec3::X, DVec3::Y);
    if perpendicular {
        // Standing on the emitter's edge y = 1, facing −y.
        add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 1.0, 0.0), DVec3::X, DVec3::Z);
    } else {
        add_quad(&mut s, "receiver", grey, DVec3::new(0.0, 0.0, 1.0), DVec3::Y, DVec3::X);
    }
    s
}

/// Meshes and solves `scene` as `hemirad render` does with `settings`.
fn run(scene: Scene, settings: &Settings) -> Solved {
    let cancel = CancelToken::new();
    let prepared = pipeline::prepare(scene, settings, &Caps::default(), 0.0, &cancel).expect("the scene prepares");
    pipeline::solve(&prepared, &cancel, &mut hemirad::solver::Quiet)
}

/// The receiver's mean radiosity (as solved, and as displayed) relative to `B = ρ F E`, one
/// bounce: the emitter reflects nothing, so nothing comes back.
fn plate_errors(perpendicular: bool, settings: &Settings) -> (f64, f64, Solved) {
    let solved = run(plates(perpendicular), settings);
    let f = if perpendicular { perpendicular_rectangles(1.0, 1.0, 1.0) } else { parallel_rectangles(1.0, 1.0, 1.0) };
    let exact = 0.5 * f;
    let mesh = &solved.model.mesh;
    let raw = surface_mean(mesh, &solved.solution.radiosity, 1).r / exact - 1.0;
    let shown = surface_mean(mesh, &solved.display, 1).r / exact - 1.0;
    (raw, shown, solved)
}

/// What is shown at the defaults keeps no over-shot power: overshooting used to leave its negative
/// remainder in the answer (+0.23 % shown, +0.63 % solved on the parallel plates; +0.15 % and
/// +0.57 % on the perpendicular ones).
#[test]
fn plates_at_the_defaults_match_the_closed_form() {
    // Measured +0.040 % and +0.003 % shown (−0.096 % and −0.142 % solved: the unshot remainder is
    // the ambient term's to show). Spread evenly, the ambient term showed −0.075 % and −0.070 %:
    // half of it went to the black emitter, where the emitter's own unshot light never lands. The
    // target is ±0.1 %; the bound sits between the two.
    for (perpendicular, bound) in [(false, 0.0006), (true, 0.0006)] {
        let (raw, shown, solved) = plate_errors(perpendicular, &Settings::default());
        let s = &solved.solution;
        let net = s.energy.unshot.sum() / s.energy.emitted.sum();
        println!(
            "{}: {} elements, {} patches, {} shots, unshot {:.3} % (net {:+.3} %): receiver mean {:+.4} % solved, {:+.4} % shown",
            if perpendicular { "perpendicular" } else { "parallel" },
            solved.model.mesh.elements.len(),
            solved.model.mesh.patches.len(),
            s.progress.shots,
            s.progress.unshot_fraction * 100.0,
            net * 100.0,
            raw * 100.0,
            shown * 100.0
        );
        assert!(shown.abs() < bound, "shown {shown}");
        assert!(raw.abs() < 0.002, "solved {raw}");
        assert!(s.energy.unshot.sum() >= 0.0, "over-shot power left: {:?}", s.energy.unshot);
    }
}

/// Per surface: (elements, shooting patches), both sides counted.
fn patches_per_surface(mesh: &hemirad::mesh::Mesh) -> Vec<(usize, usize)> {
    let mut out = vec![(0, std::collections::BTreeSet::new()); mesh.surfaces.len()];
    for e in &mesh.elements {
        let s = &mut out[e.surface as usize];
        s.0 += 1;
        s.1.insert(e.patch);
    }
    out.into_iter().map(|(n, p)| (n, p.len())).collect()
}

/// Shooting patches hold about `patch_elements` elements on every surface, emitters included
/// (emitting elements used to shoot one by one: 8 192 of the plates' 8 704 patches).
#[test]
fn patches_hold_their_size_on_every_surface() {
    let cornell =
        hemirad::scene::load_slice(hemirad::DEFAULT_SCENE, &hemirad::scene::NoExternal, "cornell", &Default::default())
            .expect("the built-in scene loads");
    let settings = Settings::default();
    for (name, scene) in [("plates", plates(false)), ("cornell", cornell)] {
        let cancel = CancelToken::new();
        let prepared = pipeline::prepare(scene, &settings, &Caps::default(), 0.0, &cancel).expect("prepares");
        let mesh = &prepared.model.mesh;
        let per = settings.patch_elements as f64;
        println!("{name}: {} elements, {} patches", mesh.elements.len(), mesh.patches.len());
        for (s, (n, p)) in patches_per_surface(mesh).into_iter().enumerate() {
            let want = n as f64 / per;
            println!("  surface {s}: {n} elements in {p} patches ({:.2}× elements / patch-elements)", p as f64 / want);
            // A light carrying more than `STRONG_EMITTER` of the power per group shoots element by
            // element (the Cornell box's); the plates' emitter does not.
            let strong = name == "cornell"
                && mesh.elements.iter().any(|e| e.surface as usize == s && e.emission.max_channel() > 0.0);
            if strong {
                assert_eq!(p, n, "{name} surface {s}: the strong light's elements shoot alone");
                continue;
            }
            // Measured 1.00× everywhere but the Cornell floor (1.12×: cut around the blocks).
            assert!(
                p as f64 <= 1.5 * want && p as f64 >= want / 1.5,
                "{name} surface {s}: {p} patches of {n} elements"
            );
        }
    }
}

/// A quad `origin + s u + t v` as glTF corners, front along u × v.
fn corners(o: [f32; 3], u: [f32; 3], v: [f32; 3]) -> [[f32; 3]; 4] {
    let add = |a: [f32; 3], b: [f32; 3]| [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
    [o, add(o, u), add(add(o, u), v), add(o, v)]
}

/// The quad as two triangles, or (`sliver`) as a 1000:1 sliver along its diagonal with two
/// triangles beside it, plus four zero-area triangles (two collinear, two with a repeated corner),
/// as CAD exports leave them.
fn quad_mesh(c: [[f32; 3]; 4], sliver: bool) -> (Vec<[f32; 3]>, Vec<u32>) {
    let mut p = c.to_vec();
    if !sliver {
        return (p, vec![0, 1, 2, 0, 2, 3]);
    }
    let lerp = |a: [f32; 3], b: [f32; 3], t: f32| [0, 1, 2].map(|k| a[k] + (b[k] - a[k]) * t);
    let mid = lerp(c[0], c[2], 0.5);
    let diag = (0..3).map(|k| (c[2][k] - c[0][k]).powi(2)).sum::<f32>().sqrt();
    let to_c3 = (0..3).map(|k| (c[3][k] - mid[k]).powi(2)).sum::<f32>().sqrt();
    // P is 1/1000 of the diagonal off its midpoint, towards corner 3.
    p.push(lerp(mid, c[3], diag / 1000.0 / to_c3)); // 4
    p.push(mid); // 5
    p.push(lerp(c[0], c[1], 0.5)); // 6
    let idx = vec![
        0, 1, 2, // the other half
        0, 2, 4, // the sliver
        0, 4, 3, 4, 2, 3, // beside it
        0, 5, 2, // zero area: collinear, along the diagonal
        0, 6, 1, // zero area: collinear, along an edge
        1, 1, 2, // repeated corners
        3, 0, 3,
    ];
    (p, idx)
}

/// A 1 m room seen from inside with a ceiling light, a table top and a picture hung in front of
/// the back wall, and a camera by the front wall; with `slivers` the table top and the picture
/// are triangulated badly ([`quad_mesh`]). Neither touches another surface, so no contact cut
/// re-triangulates them on its way.
fn room_gltf(slivers: bool) -> String {
    let wall = |name: &'static str, c: [[f32; 3]; 4], bad: bool, color: [f32; 3]| {
        let (p, i) = quad_mesh(c, bad);
        Obj { base_color: color, ..Obj::new(name, p, i) }
    };
    let objects = vec![
        wall("floor", corners([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), false, [0.7, 0.7, 0.7]),
        wall("back", corners([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]), false, [0.6, 0.6, 0.6]),
        wall("table", corners([0.25, 0.35, 0.3], [0.0, 0.0, 0.4], [0.5, 0.0, 0.0]), slivers, [0.8, 0.6, 0.4]),
        wall("picture", corners([0.2, 0.4, 0.01], [0.6, 0.0, 0.0], [0.0, 0.4, 0.0]), slivers, [0.3, 0.4, 0.8]),
        wall("ceiling", corners([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]), false, [0.7, 0.7, 0.7]),
        wall("left", corners([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]), false, [0.7, 0.2, 0.2]),
        wall("right", corners([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]), false, [0.2, 0.7, 0.2]),
        wall("front", corners([0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]), false, [0.5, 0.5, 0.5]),
        Obj {
            emission: [1.0; 3],
            strength: Some(8.0),
            base_color: [0.0; 3],
            ..wall("light", corners([0.35, 0.99, 0.35], [0.3, 0.0, 0.0], [0.0, 0.0, 0.3]), false, [0.0; 3])
        },
    ];
    gltf_json(&objects, Some([0.5, 0.5, 0.98]))
}

/// Renders `gltf` at the default settings (but `seed` and the meshing version), 128 × 128.
fn render_room(gltf: &str, seed: u64, meshing: u32) -> (hemirad::render::LinearImage, Solved) {
    let scene =
        hemirad::scene::load_slice(gltf.as_bytes(), &hemirad::scene::NoExternal, "room.gltf", &Default::default())
            .expect("the room loads");
    let settings =
        Settings { width: Some(128), height: Some(128), seed, meshing: Some(meshing), ..Settings::default() };
    let cancel = CancelToken::new();
    let prepared = pipeline::prepare(scene, &settings, &Caps::default(), 0.0, &cancel).expect("prepares");
    let solved = pipeline::solve(&prepared, &cancel, &mut hemirad::solver::Quiet);
    (prepared.render(&solved.model, &solved.display, None), solved)
}

/// A 1000:1 sliver and zero-area triangles in a surface that touches nothing render as the plain
/// quad does: they used to put the room 2.76 % (relative L2, all pixels) away from its twin. With
/// the penumbra lines of meshing version 5 too: under version 4 the slivered table's lines could
/// not be triangulated, so the whole room was meshed without penumbra lines (3.1 % from its twin);
/// version 5 gives up on that region's lines only.
#[test]
fn slivers_and_zero_area_triangles_render_like_plain_quads() {
    for meshing in [hemirad::settings::DEFAULT_MESHING, 5] {
        let (plain, a) = render_room(&room_gltf(false), 0, meshing);
        let (bad, b) = render_room(&room_gltf(true), 0, meshing);
        let err = hemirad::metrics::relative_l2(&bad, &plain, None).expect("same size");
        let total =
            |im: &hemirad::render::LinearImage| im.pixels.iter().map(|p| f64::from(p[0] + p[1] + p[2])).sum::<f64>();
        println!("room, meshing {meshing}: pixel sums {} and {}", total(&plain), total(&bad));
        let off: Vec<bool> = plain.pixels.iter().map(|p| p[0] < 2.0).collect();
        let off_err = hemirad::metrics::relative_l2(&bad, &plain, Some(&off)).expect("same size");
        println!("room, meshing {meshing}: off the light {:.3} %", off_err * 100.0);
        println!(
            "room, meshing {meshing}: plain {} elements / {} patches, slivers {} elements / {} patches ({:?}): \
             relative L2 {:.3} %",
            a.model.mesh.elements.len(),
            a.model.mesh.patches.len(),
            b.model.mesh.elements.len(),
            b.model.mesh.patches.len(),
            b.model.mesh.stats.contact,
            err * 100.0
        );
        assert_eq!(b.model.mesh.stats.contact.slivers, 4, "the slivers were not re-triangulated");
        if meshing >= 5 {
            assert!(b.model.mesh.stats.contact.cut > 0, "the penumbra lines were given up everywhere");
        }
        // The target: within what the solve's own noise changes.
        assert!(err < 0.005, "meshing {meshing}: relative L2 {err}");
    }
}
