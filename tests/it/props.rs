//! Property test over random triangle soups built in code (`Scene::add_material` / `add_surface`):
//! degenerate triangles, huge and tiny coordinates (to the 1e9 m limit and past it, denormals),
//! NaN and infinities, duplicated and coplanar overlapping faces, reflectance from 0 to 1, emission
//! from 0 to very bright, single- and double-sided, point, spot and directional lights, a sky (uniform or overcast, or the
//! default one a scene without light gets) and a ground. Every case must mesh,
//! solve and render without a panic, with finite, non-negative light, a balanced energy ledger
//! after every shot, no shot reflecting more than it shoots, and the solve stopping by its own
//! test or its shot limit (`invariants.rs`).

use crate::invariants::{check_scene, settings, Outcome};
use glam::Vec3;
use hemirad::color::Irradiance;
use hemirad::color::{Radiance, Rgb};
use hemirad::scene::{Material, PointLight, Scene, Sky, Spot, Sun};
use hemirad::settings::{Settings, SkyChoice};
use hemirad::solver::StopReason;
use proptest::prelude::*;

/// A coordinate: mostly ordinary, sometimes hostile.
fn coord() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => -4.0f32..4.0,
        1 => Just(0.0f32),
        1 => prop_oneof![Just(1e9f32), Just(-1e9f32), Just(9.99e8f32), Just(1.0001e9f32), Just(f32::MAX), Just(-f32::MAX)],
        1 => prop_oneof![1e6f32..1e9, -1e9f32..-1e6],
        1 => prop_oneof![1e-30f32..1e-6, -1e-6f32..-1e-30],
        1 => (1u32..0x0080_0000).prop_map(f32::from_bits), // denormals
        1 => prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY)],
    ]
}

fn point() -> impl Strategy<Value = Vec3> {
    (coord(), coord(), coord()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

fn channel(max: f64) -> impl Strategy<Value = f64> {
    prop_oneof![2 => Just(0.0), 1 => Just(max), 4 => 0.0..=max]
}

fn material() -> impl Strategy<Value = Material> {
    let emission = prop_oneof![
        3 => Just(0.0),
        2 => 0.0f64..10.0,
        1 => 1e3f64..1e6,
        1 => prop_oneof![Just(1e12), Just(1e20), Just(f64::from(f32::MAX))],
    ];
    ((channel(1.0), channel(1.0), channel(1.0)), emission, any::<bool>()).prop_map(|((r, g, b), e, double_sided)| {
        Material {
            source: None,
            reflectance: Rgb::new(r, g, b),
            emission: Radiance(Rgb::splat(e)),
            double_sided,
            textures: Default::default(),
        }
    })
}

/// One surface: random triangles over a random vertex set, or structured trouble.
#[derive(Clone, Debug)]
enum Shape {
    /// Random vertices and triangles (indices in range, repeats allowed: degenerate).
    Soup(Vec<Vec3>, Vec<[u32; 3]>),
    /// A quad of the given size at a corner, to build duplicates and overlaps from.
    Quad { origin: Vec3, u: Vec3, v: Vec3 },
}

fn shape() -> impl Strategy<Value = Shape> {
    prop_oneof![
        prop::collection::vec(point(), 3..10).prop_flat_map(|p| {
            let n = p.len() as u32;
            (Just(p), prop::collection::vec([0..n, 0..n, 0..n], 1..10)).prop_map(|(p, t)| Shape::Soup(p, t))
        }),
        (point(), point(), point()).prop_map(|(origin, u, v)| Shape::Quad { origin, u, v }),
        // Ordinary quads, so many cases have real, lit geometry.
        ((-2.0f32..2.0, -2.0f32..2.0, -2.0f32..2.0), 0usize..3, 0.1f32..3.0).prop_map(|((x, y, z), axis, s)| {
            let (u, v) = [(Vec3::X, Vec3::Y), (Vec3::Y, Vec3::Z), (Vec3::Z, Vec3::X)][axis];
            Shape::Quad { origin: Vec3::new(x, y, z), u: u * s, v: v * s }
        }),
    ]
}

/// What to do with a surface after adding it.
#[derive(Clone, Copy, Debug)]
enum Twin {
    None,
    /// The same triangles again (same material or the next).
    Duplicate,
    /// The same triangles facing the other way.
    Flipped,
    /// Coplanar, shifted half a triangle along its own plane: overlapping faces.
    Overlap,
}

fn twin() -> impl Strategy<Value = Twin> {
    prop_oneof![4 => Just(Twin::None), 1 => Just(Twin::Duplicate), 1 => Just(Twin::Flipped), 1 => Just(Twin::Overlap)]
}

fn light() -> impl Strategy<Value = PointLight> {
    (
        (-4.0f32..4.0, -4.0f32..4.0, -4.0f32..4.0).prop_map(|(x, y, z)| Vec3::new(x, y, z)),
        prop_oneof![Just(0.0), 0.0f64..100.0, Just(1e9)],
        any::<bool>(),
        0.0f32..1.6,
        0.0f32..1.6,
    )
        .prop_map(|(position, i, spot, a, b)| PointLight {
            node: hemirad::scene::Named { index: 0, name: None },
            position,
            intensity: Rgb::splat(i),
            spot: spot.then_some(Spot { axis: Vec3::NEG_Y, inner: a.min(b), outer: a.max(b) }),
        })
}

fn sun() -> impl Strategy<Value = Sun> {
    ((-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0), prop_oneof![Just(0.0), 0.0f64..100.0, Just(1e9)]).prop_map(
        |((x, y, z), e)| Sun {
            node: hemirad::scene::Named { index: 0, name: None },
            direction: glam::DVec3::new(x, y, z).try_normalize().unwrap_or(glam::DVec3::NEG_Y),
            irradiance: Irradiance(Rgb::splat(e)),
        },
    )
}

fn sky() -> impl Strategy<Value = SkyChoice> {
    let l = prop_oneof![Just(0.0), 0.0f64..10.0, Just(1e9)].prop_map(|l| Radiance(Rgb::splat(l)));
    prop_oneof![
        2 => Just(SkyChoice::Auto),
        1 => Just(SkyChoice::None),
        1 => l.clone().prop_map(|l| SkyChoice::Given(Sky::Uniform(l))),
        1 => l.prop_map(|l| SkyChoice::Given(Sky::Overcast(l))),
    ]
}

#[derive(Clone, Debug)]
struct Soup {
    materials: Vec<Material>,
    surfaces: Vec<(Shape, usize, Twin)>,
    lights: Vec<PointLight>,
    suns: Vec<Sun>,
    sky: SkyChoice,
    ground: Option<f64>,
}

fn soup() -> impl Strategy<Value = Soup> {
    (
        prop::collection::vec(material(), 1..4),
        prop::collection::vec((shape(), 0usize..4, twin()), 1..6),
        prop::collection::vec(light(), 0..2),
        prop::collection::vec(sun(), 0..2),
        sky(),
        prop_oneof![3 => Just(None), 1 => (0.0f64..0.999).prop_map(Some)],
    )
        .prop_map(|(materials, surfaces, lights, suns, sky, ground)| Soup {
            materials,
            surfaces,
            lights,
            suns,
            sky,
            ground,
        })
}

fn build(soup: &Soup) -> Scene {
    let mut scene = Scene::new();
    for m in &soup.materials {
        scene.add_material(m.clone());
    }
    let n = soup.materials.len();
    for (k, (shape, m, twin)) in soup.surfaces.iter().enumerate() {
        let (p, t) = match shape {
            Shape::Soup(p, t) => (p.clone(), t.clone()),
            Shape::Quad { origin, u, v } => {
                (vec![*origin, *origin + *u, *origin + *u + *v, *origin + *v], vec![[0, 1, 2], [0, 2, 3]])
            }
        };
        let m = m % n;
        scene.add_surface(&format!("s{k}"), m, p.clone(), t.clone()).unwrap();
        match twin {
            Twin::None => {}
            Twin::Duplicate => {
                scene.add_surface(&format!("s{k}-dup"), (m + 1) % n, p, t).unwrap();
            }
            Twin::Flipped => {
                let t = t.iter().map(|&[a, b, c]| [a, c, b]).collect();
                scene.add_surface(&format!("s{k}-flip"), m, p, t).unwrap();
            }
            Twin::Overlap => {
                let shift = p.get(1).zip(p.first()).map_or(Vec3::ZERO, |(a, b)| (*a - *b) * 0.5);
                let q = p.iter().map(|x| *x + shift).collect();
                scene.add_surface(&format!("s{k}-overlap"), m, q, t).unwrap();
            }
        }
    }
    scene.lights.points = soup.lights.clone();
    scene.lights.suns = soup.suns.clone();
    scene
}

/// The tiny job of [`settings`] with the soup's sky and ground.
fn job(soup: &Soup) -> Settings {
    Settings { sky: soup.sky, ground: soup.ground, ..settings() }
}

#[test]
fn triangle_soups_keep_every_invariant() {
    // A fixed seed keeps the default run reproducible; HEMIRAD_PROPTEST_CASES=n with a random
    // seed (HEMIRAD_PROPTEST_RANDOM=1) explores further.
    let cases = std::env::var("HEMIRAD_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(64);
    let config = ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() };
    let mut runner = if std::env::var_os("HEMIRAD_PROPTEST_RANDOM").is_some() {
        proptest::test_runner::TestRunner::new(config)
    } else {
        let rng = proptest::test_runner::TestRng::deterministic_rng(proptest::test_runner::RngAlgorithm::ChaCha);
        proptest::test_runner::TestRunner::new_with_rng(config, rng)
    };
    let solved = std::cell::Cell::new(0usize);
    let result = runner.run(&soup(), |soup| {
        match check_scene(build(&soup), &job(&soup)) {
            Outcome::Solved(stop) => {
                prop_assert!(matches!(stop, StopReason::Converged | StopReason::MaxShots), "{stop:?}");
                solved.set(solved.get() + 1);
            }
            Outcome::NotPrepared | Outcome::Refused => {}
        }
        Ok(())
    });
    if let Err(e) = result {
        panic!("{e}");
    }
    // Most cases have lit, solvable geometry; the property is not vacuous.
    println!("{} of {cases} cases solved", solved.get());
    assert!(solved.get() >= cases as usize / 4, "only {} of {cases} cases reached the solver", solved.get());
}
