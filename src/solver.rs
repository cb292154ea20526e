//! Progressive refinement radiosity (Cohen, Chen, Wallace & Greenberg 1988), in power form.
//!
//! Every element starts with its emission as unshot radiosity. Each shot picks the shooter with the
//! most unshot **power** `ΔΦ_i = ΔB_i A_i` (channel sum), renders one hemicube at it to get the row
//! `F_ij`, and gives each receiving element `ΔΦ_j = ρ_j ΔΦ_i F_ij`, added to both its radiosity
//! (`B_j += ΔΦ_j / A_j`) and the unshot power of its patch. This is the seed's update
//! `ΔB_j = ρ_j ΔB_i F_ij A_i/A_j` (reciprocity `F_ji = F_ij A_i / A_j`) multiplied through by `A_j`,
//! which never divides by a tiny area to form a factor: since the exact hemicube row sums to at most
//! 1, no shot can hand out more power than it shoots — energy is never created, whatever the aliasing.
//!
//! Shooters are patches (groups of a few coplanar elements, [`crate::mesh::Patch`]) while elements
//! receive: substructuring (Cohen, Greenberg, Immel & Brock 1986). Shots scale with the patch count,
//! the picture with the element count. With one element per patch this is plain element shooting.
//!
//! Only one row of `F` exists at a time (O(N) memory). Energy is accumulated in f64. The loop stops
//! when the unshot power falls below `threshold` × the emitted power, at a shot limit, at a time
//! limit, or when cancelled, and says which. Results depend only on the inputs: the shooter is the
//! first maximum in element order and every sum runs in a fixed order.
//!
//! The ambient term (Cohen et al. 1988, §2.2 of RADIOSITY.md) makes unconverged states displayable:
//! the unshot power is assumed spread evenly and bounced with the area-mean reflectance. For open
//! scenes it uses the measured fraction `f` of shot power that landed on elements, so that
//! `H_amb = f U / A / (1 − f ρ̄)` instead of assuming a closed room.

use crate::color::Rgb;
use crate::hemicube::{Coverage, Hemicube, Interrupted, Resolution, OCCLUDER};
use crate::mesh::{Mesh, NO_ELEMENT};
use crate::visibility::Visibility;
use glam::{DVec3, Vec3};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The eye is lifted off the shooter by this fraction of the shooter's size (√area), so coplanar
/// neighbours fall below its tangent plane instead of z-fighting on the horizon (RADIOSITY.md §1.3).
const EYE_LIFT: f64 = 1e-4;
/// Geometry nearer than this fraction of the shooter's size along a face's axis is clipped; it must
/// be far below any element size so contacts do not leak (RADIOSITY.md §1.3).
const NEAR_FRACTION: f64 = 1e-3;

/// Default stopping threshold: unshot power below 1 % of the emitted power. The ambient term covers
/// the rest for display: going on to 0.1 % changes the Cornell box's image error against a path
/// tracer from 3.87 % to 3.85 % for 1.7× the time.
pub const DEFAULT_THRESHOLD: f64 = 1e-2;
/// Default hemicube resolution (pixels along the top face's edge).
pub const DEFAULT_HEMICUBE: usize = 128;

/// How to solve.
#[derive(Clone, Debug)]
pub struct SolverSettings {
    /// Hemicube resolution R (even, ≥ 2).
    pub hemicube: usize,
    /// Stop when unshot power / emitted power falls below this.
    pub threshold: f64,
    pub max_shots: Option<u64>,
    pub time_limit: Option<Duration>,
    /// Turn each shot's hemicube by a random angle about the normal and move its eye to a random
    /// point of the shooter (seeded), so aliasing turns into noise that averages out over shots
    /// instead of lining up into patterns (RADIOSITY.md §1.6). Off: every shot looks from the
    /// shooter's centroid in a fixed frame.
    pub randomize: bool,
    /// Seed of the rotations and eye positions; the same seed gives the same result.
    pub seed: u64,
    /// Overshooting factor ω (Feda & Purgathofer 1992): each shot hands out ω × the unshot power.
    /// `None` picks ω from the area-mean reflectance ρ̄ as 1 + 0.6 ρ̄² (1.15 at ρ̄ = 0.5, 1.54 at
    /// 0.95, close to the best values measured in RADIOSITY.md §2.3); `Some(1.0)` is plain shooting.
    pub overshoot: Option<f64>,
    /// How a shot's form factors are computed.
    pub form_factors: FormFactors,
    /// A shot carrying less than this fraction of the emitted power renders its hemicube at half
    /// the resolution (a quarter of the pixels); 0 never does. See [`DEFAULT_WEAK_SHOT`].
    pub weak_shot: f64,
    /// A shot carrying more than this fraction of the emitted power renders its hemicube at twice
    /// the resolution (four times the pixels); 0 never does. See [`DEFAULT_STRONG_SHOT`].
    pub strong_shot: f64,
}

/// Default [`SolverSettings::weak_shot`]. Most shots of a solve carry little power: on the Cornell
/// box (budget 16 000, 14 266 elements) the first 575 of 2 591 shots carry more than 0.1 % of the
/// emitted power, and all but 3 of the rest less. A weak shot's aliasing is as large per pixel but
/// weighted by its small power, and the per-shot random rotation turns it into noise that averages
/// over the many such shots. Measured there (`hemirad render --width 256 --height 256`, image
/// error off the light against the path-traced reference, seeds 0–2): 1.91/1.94/1.91 % with every
/// shot at full resolution and 1.91/1.94/1.91 % with this default, for 0.75× the wall time
/// (paired runs, 5 each).
pub const DEFAULT_WEAK_SHOT: f64 = 1e-3;

/// Default [`SolverSettings::strong_shot`]. The few shots that carry most of the light (the
/// emitters' and the first bounces') decide most of the picture, and their aliasing does not
/// average out over many shots the way the weak shots' does: a receiver smaller than a pixel's
/// footprint gets none or a whole pixel of the light's power. Rendering them at 2R costs four times
/// the pixels for a few dozen shots (on the Cornell box at the defaults, 1.08× the solve time).
/// Measured on the Cornell box (`hemirad render --width 256 --height 256`, image error off the light
/// against the path-traced reference): see the README's accuracy section.
pub const DEFAULT_STRONG_SHOT: f64 = 5e-3;

/// Form factor methods (`--form-factors`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FormFactors {
    /// One hemicube per shot, at a point of the shooter.
    Hemicube,
    /// The hemicube, except for receivers near the shooter (closer than [`NEAR_FIELD`] times the
    /// larger of their sizes): those get the exact factor from their centroid to the shooter's
    /// polygon (Lambert's contour integral) times a ray-cast visibility fraction, through
    /// reciprocity (Baum, Rushmeier & Winget 1989; Wallace, Elmquist & Haines 1989).
    Hybrid,
    /// Every receiver as `Hybrid` treats near ones: no hemicube at all.
    Raycast,
}

impl FormFactors {
    pub fn as_str(self) -> &'static str {
        match self {
            FormFactors::Hemicube => "hemicube",
            FormFactors::Hybrid => "hybrid",
            FormFactors::Raycast => "raycast",
        }
    }
}

/// Receivers within this many shooter (or receiver) sizes of the shooter's centre are treated as
/// near field by [`FormFactors::Hybrid`]: there the one-point hemicube is off by tens of per cent
/// (RADIOSITY.md §1.5: a 0.1 × 0.1 element touching a unit shooter's edge gets 0.122 instead of
/// 0.461), while two sizes away the point-source error is a few per cent and falls as 1/d².
pub const NEAR_FIELD: f64 = 2.0;

impl Default for SolverSettings {
    fn default() -> Self {
        SolverSettings {
            hemicube: DEFAULT_HEMICUBE,
            threshold: DEFAULT_THRESHOLD,
            max_shots: None,
            time_limit: None,
            randomize: true,
            seed: 0,
            form_factors: FormFactors::Hybrid,
            overshoot: None,
            weak_shot: DEFAULT_WEAK_SHOT,
            strong_shot: DEFAULT_STRONG_SHOT,
        }
    }
}

/// Eyes are placed in the shooter's triangle shrunk by this factor about its centroid, keeping them
/// well clear of neighbouring walls (an eye nearer a wall than the near plane would see through it).
const JITTER_SHRINK: f64 = 0.8;

/// The solid angle a point light shines into, weighted by its falloff: 4π, or for a spot
/// `2π ∫ falloff(θ) sin θ dθ` (Simpson's rule; the falloff is smooth).
fn light_solid_angle(light: &crate::scene::PointLight) -> f64 {
    match light.spot {
        None => 4.0 * std::f64::consts::PI,
        Some(spot) => {
            let local = crate::scene::Spot { axis: Vec3::Z, ..spot };
            let outer = f64::from(spot.outer).clamp(0.0, std::f64::consts::PI);
            let n = 2000;
            let h = outer / n as f64;
            let g = |t: f64| {
                let d = Vec3::new(t.sin() as f32, 0.0, t.cos() as f32);
                f64::from(local.falloff(d)) * t.sin()
            };
            let mut sum = g(0.0) + g(outer);
            for k in 1..n {
                sum += g(k as f64 * h) * if k % 2 == 1 { 4.0 } else { 2.0 };
            }
            2.0 * std::f64::consts::PI * sum * h / 3.0
        }
    }
}

/// At most this many numbers (8 bytes each) of near-field factors are kept between shots: 64 MiB.
/// A patch usually shoots several times, and its factors depend on geometry only.
const NEAR_CACHE_ENTRIES: usize = 8 << 20;

/// The near field of one patch: its near receivers `(j, at)` in grid order, and for each receiver
/// with any light (`at != u32::MAX`) the factors `F_je` to the patch's elements at
/// `factors[at..at + members]`.
#[derive(Clone, Default)]
struct NearRows {
    entries: Vec<(u32, u32)>,
    factors: Vec<f64>,
}

/// The form factor from receiver `e`'s centroid to a source element (centroid `c`, normal `n`,
/// polygon `corners`): the exact unoccluded point-to-polygon factor (Baum et al. 1989) times one
/// shadow ray between the centroids (Wallace et al. 1989); zero unless each faces the other.
fn element_factor(vis: &Visibility, e: &crate::mesh::Element, c: DVec3, n: DVec3, corners: &[DVec3; 3]) -> f64 {
    let to = c - e.centroid;
    if n.dot(to) >= 0.0 || e.normal.dot(to) <= 0.0 {
        return 0.0;
    }
    let poly = crate::analytic::clip_to_hemisphere(e.centroid, e.normal, corners);
    if poly.len() < 3 {
        return 0.0;
    }
    let unoccluded = crate::analytic::point_to_polygon(e.centroid, e.normal, &poly);
    if unoccluded > 0.0 && vis.clear(e.centroid, e.normal, c, n) {
        unoccluded
    } else {
        0.0
    }
}

/// A uniform grid over element centroids, to find the elements near a point without a scan.
struct NearGrid {
    cell: f64,
    cells: std::collections::HashMap<(i64, i64, i64), Vec<u32>>,
}

impl NearGrid {
    fn new(mesh: &Mesh) -> Self {
        // About a patch across, so a near-field query touches a few dozen cells.
        let patch = mesh.patches.iter().map(|p| p.area.sqrt()).fold(0.0, f64::max);
        let cell = (NEAR_FIELD * patch).max(mesh.extent * 1e-6).max(1e-12);
        let mut cells: std::collections::HashMap<(i64, i64, i64), Vec<u32>> = std::collections::HashMap::new();
        for (j, e) in mesh.elements.iter().enumerate() {
            cells.entry(Self::key(e.centroid, cell)).or_default().push(j as u32);
        }
        NearGrid { cell, cells }
    }

    fn key(p: DVec3, cell: f64) -> (i64, i64, i64) {
        ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64, (p.z / cell).floor() as i64)
    }

    /// Elements whose centroids may lie within `radius` of `p` (whole cells; in element order).
    fn query(&self, p: DVec3, radius: f64) -> Vec<u32> {
        let (lo, hi) = (Self::key(p - DVec3::splat(radius), self.cell), Self::key(p + DVec3::splat(radius), self.cell));
        let mut out = Vec::new();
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
        out
    }
}

/// Elements whose normals are within about 1° of their patch's count as coplanar with it.
const COPLANAR_COS: f64 = 0.99985;

/// SplitMix64 (Steele, Lea & Flood 2014): a well-mixed 64-bit hash for seeding per-shot randomness.
fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Three uniform numbers in [0, 1) for shot `shot` under `seed`.
fn shot_randoms(seed: u64, shot: u64) -> [f64; 3] {
    let mut h = splitmix64(seed ^ splitmix64(shot));
    [0, 1, 2].map(|_| {
        h = splitmix64(h);
        (h >> 11) as f64 / (1u64 << 53) as f64
    })
}

/// Why the loop ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopReason {
    Converged,
    MaxShots,
    TimeLimit,
    Cancelled,
}

impl StopReason {
    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::Converged => "converged",
            StopReason::MaxShots => "max_shots",
            StopReason::TimeLimit => "time_limit",
            StopReason::Cancelled => "cancelled",
        }
    }
}

/// A cheap, cloneable cancellation flag (an atomic), checked between shots and inside long shots.
#[derive(Clone, Debug, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    pub fn new() -> Self {
        CancelToken::default()
    }
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Where the power went so far, W per channel. Invariant (checked in tests):
/// `emitted = absorbed + escaped + unshot` to rounding.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Energy {
    /// Σ E_i A_i.
    pub emitted: Rgb,
    /// Total power shot.
    pub shot: Rgb,
    /// Reflected on into receivers' unshot power.
    pub reflected: Rgb,
    /// Landed and absorbed (1 − ρ of what elements received, plus all that hit non-radiating backs).
    pub absorbed: Rgb,
    /// Left the scene.
    pub escaped: Rgb,
    /// Still unshot.
    pub unshot: Rgb,
}

/// Progress after a shot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Progress {
    pub shots: u64,
    /// Unshot / emitted power (channel sums); 0 when nothing emits.
    pub unshot_fraction: f64,
    pub elapsed: Duration,
    pub elements: usize,
}

/// Watches a solve. Called after every shot with the solver in a consistent state, on the thread
/// that runs the solve (a worker of the current rayon pool).
pub trait Observer: Send {
    fn on_shot(&mut self, _solver: &Solver<'_>) {}
}

/// An observer that does nothing.
pub struct Quiet;
impl Observer for Quiet {}

/// A solver over one mesh. Hold it to step, observe and snapshot; the mesh is not changed.
pub struct Solver<'m> {
    mesh: &'m Mesh,
    settings: SolverSettings,
    hemicube: Hemicube,
    /// Radiosity B_j per element, W/m².
    radiosity: Vec<Rgb>,
    /// Unshot power ΔΦ_P per shooting patch, W.
    unshot: Vec<Rgb>,
    /// Power of each point light not yet shot (all of it until its one shot), W.
    light_unshot: Vec<Rgb>,
    /// Per-shot scratch: the draw list's vertices in the shooter's frame, and the side of each draw
    /// triangle the eye sees.
    local: Vec<Vec3>,
    sides: Vec<u32>,
    shots: u64,
    /// Times each patch has shot.
    patch_shots: Vec<u32>,
    /// Ray casting for near-field factors (built when the method needs it).
    visibility: Option<Visibility>,
    /// Per-shot scratch: the row as (element, F), and near-field replacements by element.
    row: Vec<(u32, f64)>,
    near: Vec<f64>,
    near_list: Vec<u32>,
    /// Each patch's exact near-field factors, found at its first shot and kept while the cache
    /// holds fewer than [`NEAR_CACHE_ENTRIES`] numbers in all (`near_cached`).
    near_cache: Vec<Option<NearRows>>,
    near_cached: usize,
    /// Per-shot scratch: radiosity (channel sum) of each of the shooter's elements, 0 if unlit.
    weights: Vec<f64>,
    near_grid: Option<NearGrid>,
    max_element_size: f64,
    energy: Energy,
    /// Over-relaxation factor in use.
    omega: f64,
    /// Σ shot power that landed on elements, and Σ shot power (channel sums), for the ambient term.
    landed_scalar: f64,
    shot_scalar: f64,
    emitted_scalar: f64,
    total_area: f64,
    mean_reflectance: Rgb,
    elapsed: Duration,
    /// Largest single-shot Σ_j F_ij seen, for reports (must stay ≤ 1).
    max_row_sum: f64,
}

/// What a finished (or stopped) solve leaves.
#[derive(Clone, Debug)]
pub struct Solution {
    /// Per element, W/m².
    pub radiosity: Vec<Rgb>,
    /// Per shooting patch, W.
    pub unshot: Vec<Rgb>,
    pub progress: Progress,
    pub stop: StopReason,
    pub energy: Energy,
    /// Irradiance added by the ambient term for display, W/m².
    pub ambient: Rgb,
}

impl<'m> Solver<'m> {
    /// Sets up the solve: B = ΔB = E. `settings.hemicube` must be even and ≥ 2.
    pub fn new(mesh: &'m Mesh, settings: SolverSettings) -> Self {
        let n = mesh.elements.len();
        let radiosity: Vec<Rgb> = mesh.elements.iter().map(|e| e.emission).collect();
        let mut unshot = vec![Rgb::ZERO; mesh.patches.len()];
        for e in &mesh.elements {
            unshot[e.patch as usize] += e.emission * e.area;
        }
        // A point light's power is I × the solid angle it lights: 4π, or its cone's (weighted).
        let light_unshot: Vec<Rgb> = mesh.lights.iter().map(|l| l.intensity * light_solid_angle(l)).collect();
        let emitted = unshot.iter().chain(&light_unshot).fold(Rgb::ZERO, |a, &b| a + b);
        let total_area = mesh.element_area();
        let mean_reflectance = if total_area > 0.0 {
            mesh.elements.iter().fold(Rgb::ZERO, |a, e| a + e.reflectance * e.area) / total_area
        } else {
            Rgb::ZERO
        };
        let needs_rays = settings.form_factors != FormFactors::Hemicube || !mesh.lights.is_empty();
        let settings_hybrid = settings.form_factors == FormFactors::Hybrid;
        let omega = settings
            .overshoot
            .unwrap_or_else(|| {
                let r = (mean_reflectance.r + mean_reflectance.g + mean_reflectance.b) / 3.0;
                1.0 + 0.6 * r * r
            })
            .clamp(1.0, 1.9);
        Solver {
            mesh,
            hemicube: Hemicube::new(settings.hemicube, n),
            settings,
            radiosity,
            unshot,
            light_unshot,
            local: vec![Vec3::ZERO; mesh.draw.positions.len()],
            sides: vec![0; mesh.draw.tris.len()],
            shots: 0,
            patch_shots: vec![0; mesh.patches.len()],
            visibility: needs_rays.then(|| Visibility::new(mesh)),
            row: Vec::new(),
            near: vec![-1.0; n],
            near_list: Vec::new(),
            near_cache: vec![None; if settings_hybrid { mesh.patches.len() } else { 0 }],
            near_cached: 0,
            weights: Vec::new(),
            near_grid: settings_hybrid.then(|| NearGrid::new(mesh)),
            max_element_size: mesh.elements.iter().map(|e| e.area.sqrt()).fold(0.0, f64::max),
            energy: Energy { emitted, unshot: emitted, ..Energy::default() },
            landed_scalar: 0.0,
            shot_scalar: 0.0,
            emitted_scalar: emitted.sum(),
            omega,
            total_area,
            mean_reflectance,
            elapsed: Duration::ZERO,
            max_row_sum: 0.0,
        }
    }

    pub fn mesh(&self) -> &'m Mesh {
        self.mesh
    }

    pub fn settings(&self) -> &SolverSettings {
        &self.settings
    }

    /// Current radiosity per element, W/m² (without the ambient term).
    pub fn radiosity(&self) -> &[Rgb] {
        &self.radiosity
    }

    pub fn energy(&self) -> Energy {
        self.energy
    }

    pub fn max_row_sum(&self) -> f64 {
        self.max_row_sum
    }

    pub fn progress(&self) -> Progress {
        Progress {
            shots: self.shots,
            unshot_fraction: self.unshot_fraction(),
            elapsed: self.elapsed,
            elements: self.radiosity.len(),
        }
    }

    /// Σ |unshot power| / emitted power (channel sums). With overshooting some patches hold
    /// negative unshot power (light handed out in advance); it counts as work left all the same.
    fn unshot_fraction(&self) -> f64 {
        if self.emitted_scalar > 0.0 {
            self.unshot.iter().chain(&self.light_unshot).map(|u| u.r.abs() + u.g.abs() + u.b.abs()).sum::<f64>()
                / self.emitted_scalar
        } else {
            0.0
        }
    }

    /// The over-relaxation factor ω in use (1 = plain shooting).
    pub fn overshoot(&self) -> f64 {
        self.omega
    }

    /// Irradiance the ambient term adds, W/m² per channel.
    pub fn ambient(&self) -> Rgb {
        if self.total_area <= 0.0 {
            return Rgb::ZERO;
        }
        // Fraction of shot power that lands on elements; before any shot assume a closed scene.
        let f = if self.shot_scalar > 0.0 { (self.landed_scalar / self.shot_scalar).clamp(0.0, 1.0) } else { 1.0 };
        // A closed scene whose every surface reflects a channel fully has no finite bounce sum;
        // capping it at a million interreflections keeps the display finite (and 0 × ∞ from NaN).
        let bounce = self.mean_reflectance.map(|r| 1.0 / (1.0 - f * r).max(1e-6));
        self.energy.unshot * bounce * (f / self.total_area)
    }

    /// Radiosity for display: `B_j + ρ_j H_amb` (the stored B is not changed).
    pub fn display_radiosity(&self) -> Vec<Rgb> {
        let amb = self.ambient();
        // Overshooting can leave a value briefly below its final one; never show light below zero.
        self.radiosity
            .iter()
            .zip(&self.mesh.elements)
            .map(|(&b, e)| (b + e.reflectance * amb).map(|c| c.max(0.0)))
            .collect()
    }

    /// The patch to shoot next: the first maximum of |unshot power|.
    fn pick_shooter(&self) -> Option<usize> {
        let mut best = None;
        let mut best_power = 0.0;
        for (i, u) in self.unshot.iter().enumerate() {
            let p = u.r.abs() + u.g.abs() + u.b.abs();
            if p > best_power {
                best_power = p;
                best = Some(i);
            }
        }
        best
    }

    /// Runs until a stop condition. `observer` sees every shot.
    ///
    /// The shots run on a worker of the current rayon pool (the global one when called from outside
    /// any): each hemicube splits its faces between two workers, and a split made from a worker
    /// wakes one sleeping thread per shot, where one made from outside the pool queues the job and
    /// blocks the caller (three thread switches per shot).
    pub fn run(&mut self, cancel: &CancelToken, observer: &mut dyn Observer) -> StopReason {
        if rayon::current_thread_index().is_some() {
            self.run_shots(cancel, observer)
        } else {
            rayon::scope(|_| self.run_shots(cancel, observer))
        }
    }

    fn run_shots(&mut self, cancel: &CancelToken, observer: &mut dyn Observer) -> StopReason {
        let start = Instant::now() - self.elapsed;
        let deadline = self.settings.time_limit.map(|t| start + t);
        let past_deadline = || deadline.is_some_and(|d| Instant::now() >= d);
        loop {
            self.elapsed = start.elapsed();
            if cancel.is_cancelled() {
                return StopReason::Cancelled;
            }
            if self.unshot_fraction() <= self.settings.threshold || self.emitted_scalar <= 0.0 {
                return StopReason::Converged;
            }
            if self.settings.max_shots.is_some_and(|m| self.shots >= m) {
                return StopReason::MaxShots;
            }
            if past_deadline() {
                return StopReason::TimeLimit;
            }
            let interrupted = || cancel.is_cancelled() || past_deadline();
            // Point lights shoot first, once each: they hold no reflected light to shoot again.
            let result = match self.light_unshot.iter().position(|u| u.sum() > 0.0) {
                Some(k) => self.shoot_light(k, &interrupted),
                None => match self.pick_shooter() {
                    Some(i) => self.shoot(i, &interrupted),
                    None => return StopReason::Converged,
                },
            };
            if result.is_err() {
                self.elapsed = start.elapsed();
                return if cancel.is_cancelled() { StopReason::Cancelled } else { StopReason::TimeLimit };
            }
            self.elapsed = start.elapsed();
            observer.on_shot(self);
        }
    }

    /// Renders the hemicube at a point of a surface with unit normal `normal`; `size` (√area of the
    /// shooter, m) scales the eye lift and the near plane. The row is then read with
    /// `self.hemicube.drain`.
    fn compute_row(
        &mut self,
        point: DVec3,
        normal: DVec3,
        size: f64,
        turn: f64,
        resolution: Resolution,
        interrupted: &(dyn Fn() -> bool + Sync),
    ) -> Result<Coverage, Interrupted> {
        let mesh = self.mesh;
        let eye = point + normal * (EYE_LIFT * size);
        let (ux, uy) = normal.any_orthonormal_pair();
        let (sin, cos) = turn.sin_cos();
        let (tx, ty) = (ux * cos + uy * sin, uy * cos - ux * sin);
        for (l, p) in self.local.iter_mut().zip(&mesh.draw.positions) {
            let d: DVec3 = *p - eye;
            *l = Vec3::new(d.dot(tx) as f32, d.dot(ty) as f32, d.dot(normal) as f32);
        }
        // A draw triangle's faces are coplanar: one of them tells which side the eye sees.
        for (side, &f) in self.sides.iter_mut().zip(&mesh.draw.face) {
            let f = &mesh.faces[f as usize];
            *side = if f.normal.dot(eye) - f.offset > 0.0 {
                0
            } else if f.back == NO_ELEMENT {
                OCCLUDER
            } else {
                1
            };
        }
        let near = (NEAR_FRACTION * size) as f32;
        self.hemicube.render(&self.local, &mesh.draw, &self.sides, near, resolution, interrupted)
    }

    /// The form factors `F_ij` from the centroid of element `i` to every element it sees (one
    /// hemicube), without changing the solve. For tests and reference comparisons.
    pub fn form_factors(&mut self, i: usize) -> (Vec<(usize, f64)>, Coverage) {
        let el = self.mesh.elements[i];
        // Never interrupted, so never an error.
        let cov = self
            .compute_row(el.centroid, el.normal, el.area.sqrt(), 0.0, Resolution::Full, &|| false)
            .unwrap_or_default();
        let mut out = Vec::new();
        self.hemicube.drain(|j, f| out.push((j, f)));
        out.sort_unstable_by_key(|e| e.0);
        (out, cov)
    }

    /// One shot from patch `i`. On interruption nothing is changed.
    pub fn shoot(&mut self, i: usize, interrupted: &(dyn Fn() -> bool + Sync)) -> Result<Coverage, Interrupted> {
        let patch = self.mesh.patches[i];
        let [a, b, t] = shot_randoms(self.settings.seed, self.shots);
        let ((point, normal), turn) = if self.settings.randomize {
            // A patch's first shot (usually its strongest) looks from its power centre, the midpoint
            // rule; later shots from a point drawn by power, averaging the one-point error down.
            let eye = if self.patch_shots[i] == 0 { self.power_centroid(i) } else { self.power_sample(i, [a, b, t]) };
            (eye, t * std::f64::consts::TAU)
        } else {
            (self.power_centroid(i), 0.0)
        };
        let mesh = self.mesh;
        let mut cov = match self.settings.form_factors {
            FormFactors::Raycast => {
                if interrupted() {
                    return Err(Interrupted);
                }
                Coverage::default()
            }
            _ => {
                let power = (self.unshot[i] * self.omega).sum().abs();
                let resolution = if power < self.settings.weak_shot * self.emitted_scalar {
                    Resolution::Half
                } else if self.settings.strong_shot > 0.0 && power > self.settings.strong_shot * self.emitted_scalar {
                    Resolution::Double
                } else {
                    Resolution::Full
                };
                self.compute_row(point, normal, patch.area.sqrt(), turn, resolution, interrupted)?
            }
        };
        self.row.clear();
        let row = &mut self.row;
        self.hemicube.drain(|j, f| row.push((j as u32, f)));
        if self.settings.form_factors != FormFactors::Hemicube {
            cov = self.replace_near_field(i, point + normal * (EYE_LIFT * patch.area.sqrt()), normal, cov);
        }
        // Overshooting: hand out ω times the unshot power, leaving (1 − ω) of it (negative for
        // ω > 1) to be taken back by a later shot of this patch.
        let shot = self.unshot[i] * self.omega;
        self.unshot[i] -= shot;
        let mut reflected = Rgb::ZERO;
        for &(j, f) in &self.row {
            // A buried element (under a block, inside a solid) is seen by a hemicube only along its
            // rim, to rounding: what lands there is absorbed, so it never gains (or, from a
            // negative overshooting shot, loses) light it cannot show or pass on.
            if mesh.buried.get(j as usize).copied().unwrap_or(false) {
                continue;
            }
            let recv = &mesh.elements[j as usize];
            let gained = recv.reflectance * shot * f;
            self.radiosity[j as usize] += gained / recv.area;
            self.unshot[recv.patch as usize] += gained;
            reflected += gained;
        }

        let landed = shot * cov.elements;
        self.energy.shot += shot;
        self.energy.reflected += reflected;
        self.energy.escaped += shot * cov.escaped;
        self.energy.absorbed += landed - reflected + shot * cov.occluders;
        self.energy.unshot = self.energy.unshot - shot + reflected;
        self.landed_scalar += landed.sum();
        self.shot_scalar += shot.sum();
        self.max_row_sum = self.max_row_sum.max(cov.elements);
        self.shots += 1;
        self.patch_shots[i] += 1;
        Ok(cov)
    }

    /// One shot of point light `k`, exactly: element `j` receives `ρ_j I Ω_j V_j`, where `Ω_j` is
    /// the solid angle the element subtends at the light (Van Oosterom & Strackee 1983), times the
    /// spot falloff toward it, and `V_j` the fraction of four shadow rays to it that are clear. A
    /// single hemicube would alias here: a point light shoots only once, so nothing averages out.
    pub fn shoot_light(&mut self, k: usize, interrupted: &(dyn Fn() -> bool + Sync)) -> Result<Coverage, Interrupted> {
        let mesh = self.mesh;
        let light = mesh.lights[k].clone();
        let Some(vis) = &self.visibility else { return Err(Interrupted) };
        let eye = light.position.as_dvec3();
        let mut landed = 0.0f64;
        self.row.clear();
        for (j, e) in mesh.elements.iter().enumerate() {
            if j % 4096 == 4095 && interrupted() {
                self.row.clear();
                return Err(Interrupted);
            }
            let to = e.centroid - eye;
            if e.normal.dot(to) >= 0.0 || mesh.buried.get(j).copied().unwrap_or(false) {
                continue;
            }
            let falloff = light.spot.map_or(1.0, |s| f64::from(s.falloff(to.normalize_or_zero().as_vec3())));
            if falloff <= 0.0 {
                continue;
            }
            let f = &mesh.faces[e.face as usize];
            let p = f.v.map(|v| mesh.positions[v as usize]);
            let omega = crate::analytic::triangle_solid_angle(eye, p);
            // Four shadow rays to the centroids of the element's midpoint subdivision.
            let (m01, m12, m20) = ((p[0] + p[1]) * 0.5, (p[1] + p[2]) * 0.5, (p[2] + p[0]) * 0.5);
            let targets =
                [(p[0] + m01 + m20) / 3.0, (m01 + p[1] + m12) / 3.0, (m20 + m12 + p[2]) / 3.0, (m01 + m12 + m20) / 3.0];
            let seen = targets.iter().filter(|t| vis.clear(eye, to.normalize_or_zero(), **t, e.normal)).count();
            let w = omega * falloff * seen as f64 / 4.0;
            if w > 0.0 {
                self.row.push((j as u32, w));
                landed += w;
            }
        }
        // Coincident or overlapping faces (a duplicated triangle soup) can each see the light over
        // the same solid angle; the light still shines into only `total` steradians.
        let total = light_solid_angle(&light);
        if landed > total {
            let scale = total / landed;
            self.row.iter_mut().for_each(|(_, w)| *w *= scale);
            landed = total;
        }
        let intensity = light.intensity;
        let mut reflected = Rgb::ZERO;
        for &(j, w) in &self.row {
            let recv = &mesh.elements[j as usize];
            let gained = recv.reflectance * intensity * w;
            self.radiosity[j as usize] += gained / recv.area;
            self.unshot[recv.patch as usize] += gained;
            reflected += gained;
        }
        let shot = std::mem::take(&mut self.light_unshot[k]);
        let landed_power = intensity * landed;
        self.energy.shot += shot;
        self.energy.reflected += reflected;
        // What does not land on a radiating side leaves the scene or is absorbed by a back face.
        self.energy.escaped += shot - landed_power;
        self.energy.absorbed += landed_power - reflected;
        self.energy.unshot = self.energy.unshot - shot + reflected;
        self.landed_scalar += landed_power.sum();
        self.shot_scalar += shot.sum();
        self.shots += 1;
        Ok(Coverage { elements: landed / total, occluders: 0.0, escaped: 1.0 - landed / total })
    }

    /// Where patch `i`'s power comes from: the centroid of its elements weighted by the power they
    /// have received (radiosity × area). A patch partly under a block holds no power under it, so it
    /// must not shoot from there (its hemicube would see only the block's inside and lose the shot).
    /// Falls back to the area centroid while nothing has been received.
    ///
    /// A patch of elements that are not coplanar (a cluster of a curved input mesh) instead looks
    /// from the centroid of its element nearest that point, along that element's normal: an eye
    /// floating off a curved cluster would near-clip the cluster's own close elements and see
    /// through the holes.
    fn power_centroid(&self, i: usize) -> (DVec3, DVec3) {
        let mesh = self.mesh;
        let p = &mesh.patches[i];
        let members = &mesh.patch_elements[p.first as usize..(p.first + p.count) as usize];
        let mut sum = DVec3::ZERO;
        let mut weight = 0.0;
        for &e in members {
            let el = &mesh.elements[e as usize];
            let w = self.radiosity[e as usize].sum() * el.area;
            sum += el.centroid * w;
            weight += w;
        }
        let point = if weight > 0.0 { sum / weight } else { p.centroid };
        let coplanar = members.iter().all(|&e| mesh.elements[e as usize].normal.dot(p.normal) > COPLANAR_COS);
        if coplanar {
            return (point, p.normal);
        }
        let nearest = members
            .iter()
            .map(|&e| &mesh.elements[e as usize])
            .min_by(|a, b| a.centroid.distance_squared(point).total_cmp(&b.centroid.distance_squared(point)));
        nearest.map_or((point, p.normal), |e| (e.centroid, e.normal))
    }

    /// A random point of patch `i`: an element drawn with probability ∝ its power, then a point of
    /// that element's inner part (shrunk about its centroid, so no eye sits on a wall's foot).
    fn power_sample(&self, i: usize, r: [f64; 3]) -> (DVec3, DVec3) {
        let mesh = self.mesh;
        let p = &mesh.patches[i];
        let members = &mesh.patch_elements[p.first as usize..(p.first + p.count) as usize];
        let power = |e: u32| self.radiosity[e as usize].sum() * mesh.elements[e as usize].area;
        let total: f64 = members.iter().map(|&e| power(e)).sum();
        // Nothing received yet (or NaN): the area centroid.
        let has_power = total > 0.0;
        if !has_power {
            return (p.centroid, p.normal);
        }
        // r[2] also sets the rotation; reuse its low bits for the element choice.
        let mut pick = (r[2] * 1024.0).fract() * total;
        let mut chosen = members[members.len() - 1];
        for &e in members {
            pick -= power(e);
            if pick <= 0.0 {
                chosen = e;
                break;
            }
        }
        let el = &mesh.elements[chosen as usize];
        let f = &mesh.faces[el.face as usize];
        let [p0, p1, p2] = f.v.map(|v| mesh.positions[v as usize]);
        let (a, b) = if r[0] + r[1] > 1.0 { (1.0 - r[0], 1.0 - r[1]) } else { (r[0], r[1]) };
        let q = p0 + (p1 - p0) * a + (p2 - p0) * b;
        let coplanar = members.iter().all(|&e| mesh.elements[e as usize].normal.dot(p.normal) > COPLANAR_COS);
        (el.centroid + (q - el.centroid) * JITTER_SHRINK, if coplanar { p.normal } else { el.normal })
    }

    /// Replaces the row's near-field entries (all entries for [`FormFactors::Raycast`]) by exact
    /// point-to-polygon factors times ray-cast visibility, through reciprocity
    /// `F_Pj = F_jP A_j / A_P`, and keeps the row's total within what the hemicube saw landing on
    /// elements (so no energy is created). Returns the updated coverage.
    fn replace_near_field(&mut self, i: usize, eye: DVec3, eye_normal: DVec3, cov: Coverage) -> Coverage {
        let mesh = self.mesh;
        let patch = &mesh.patches[i];
        let members = &mesh.patch_elements[patch.first as usize..(patch.first + patch.count) as usize];
        // The patch's power is spread over its elements as their received power is; each lit
        // element is a source of its own for the exact near-field transfer.
        let mut total = 0.0;
        self.weights.clear();
        for &e in members {
            let el = &mesh.elements[e as usize];
            let w = self.radiosity[e as usize].sum() * el.area;
            self.weights.push(if w > 0.0 { w / el.area } else { 0.0 });
            total += w.max(0.0);
        }
        if total <= 0.0 || self.visibility.is_none() {
            return cov;
        }
        self.near_list.clear();
        if self.settings.form_factors == FormFactors::Raycast {
            self.raycast_row(i, eye, eye_normal, total);
        } else {
            // F_Pj = A_j Σ_e (B_e / Σ B A) F_je: the exact factors F_je depend on geometry only, so
            // they are found once per patch (in parallel) and weighted by each shot's radiosity.
            let rows = match self.near_cache[i].take() {
                Some(rows) => rows,
                None => self.near_rows(i),
            };
            let k = members.len();
            for &(j, at) in &rows.entries {
                let mut f = 0.0;
                if at != u32::MAX {
                    let factors = &rows.factors[at as usize..at as usize + k];
                    for (b, fe) in self.weights.iter().zip(factors) {
                        f += b * fe;
                    }
                }
                self.near[j as usize] = f * mesh.elements[j as usize].area / total;
                self.near_list.push(j);
            }
            let size = rows.entries.len() + rows.factors.len();
            if self.near_cached + size <= NEAR_CACHE_ENTRIES {
                self.near_cached += size;
                self.near_cache[i] = Some(rows);
            }
        }
        self.merge_near_field(cov)
    }

    /// The exact factors `F_je` from every near receiver `j` of patch `i` to each of its elements
    /// `e`: contour integral from the receiver's centroid (Baum et al. 1989) times one shadow ray
    /// between the centroids (Wallace et al. 1989).
    fn near_rows(&self, i: usize) -> NearRows {
        use rayon::prelude::*;
        let mesh = self.mesh;
        let Some(vis) = &self.visibility else { return NearRows::default() };
        let patch = &mesh.patches[i];
        let size_p = patch.area.sqrt();
        let members = &mesh.patch_elements[patch.first as usize..(patch.first + patch.count) as usize];
        let sources: Vec<(DVec3, DVec3, [DVec3; 3])> = members
            .iter()
            .map(|&e| {
                let el = &mesh.elements[e as usize];
                (el.centroid, el.normal, mesh.polygon(el))
            })
            .collect();
        let radius = NEAR_FIELD * size_p.max(self.max_element_size);
        let candidates = self.near_grid.as_ref().map_or_else(Vec::new, |g| g.query(patch.centroid, radius));
        let per_receiver: Vec<(u32, Option<Vec<f64>>)> = candidates
            .par_iter()
            .filter_map(|&j| {
                let e = &mesh.elements[j as usize];
                if e.patch as usize == i || mesh.buried.get(j as usize).copied().unwrap_or(false) {
                    return None;
                }
                let d = e.centroid - patch.centroid;
                if d.length_squared() > (NEAR_FIELD * size_p.max(e.area.sqrt())).powi(2) {
                    return None;
                }
                let factors: Vec<f64> =
                    sources.iter().map(|&(c, n, corners)| element_factor(vis, e, c, n, &corners)).collect();
                Some((j, factors.iter().any(|&f| f > 0.0).then_some(factors)))
            })
            .collect();
        let mut rows = NearRows::default();
        for (j, factors) in per_receiver {
            match factors {
                Some(f) => {
                    rows.entries.push((j, rows.factors.len() as u32));
                    rows.factors.extend(f);
                }
                None => rows.entries.push((j, u32::MAX)),
            }
        }
        rows
    }

    /// [`FormFactors::Raycast`]: every receiver exact. Near ones as in [`Self::near_rows`], far ones
    /// from the eye point to the receiver's polygon (a fine source this far out) times one shadow ray.
    fn raycast_row(&mut self, i: usize, eye: DVec3, eye_normal: DVec3, total: f64) {
        let mesh = self.mesh;
        let Some(vis) = &self.visibility else { return };
        let patch = &mesh.patches[i];
        let size_p = patch.area.sqrt();
        let members = &mesh.patch_elements[patch.first as usize..(patch.first + patch.count) as usize];
        // The shooter's lit elements: centroid, normal, polygon, radiosity.
        let sources: Vec<(DVec3, DVec3, [DVec3; 3], f64)> = members
            .iter()
            .zip(&self.weights)
            .filter(|&(_, &b)| b > 0.0)
            .map(|(&e, &b)| {
                let el = &mesh.elements[e as usize];
                (el.centroid, el.normal, mesh.polygon(el), b)
            })
            .collect();
        for j in 0..mesh.elements.len() {
            let e = &mesh.elements[j];
            if e.patch as usize == i || mesh.buried.get(j).copied().unwrap_or(false) {
                continue;
            }
            let d = e.centroid - patch.centroid;
            if d.length_squared() > (NEAR_FIELD * size_p.max(e.area.sqrt())).powi(2) {
                let to = e.centroid - eye;
                if eye_normal.dot(to) <= 0.0 || e.normal.dot(to) >= 0.0 {
                    continue;
                }
                let poly = crate::analytic::clip_to_hemisphere(eye, eye_normal, &mesh.polygon(e));
                let unoccluded =
                    if poly.len() >= 3 { crate::analytic::point_to_polygon(eye, eye_normal, &poly) } else { 0.0 };
                self.near[j] =
                    if unoccluded > 0.0 && vis.clear(eye, eye_normal, e.centroid, e.normal) { unoccluded } else { 0.0 };
                self.near_list.push(j as u32);
                continue;
            }
            let mut f = 0.0;
            for &(c, n, corners, b) in &sources {
                f += b * element_factor(vis, e, c, n, &corners);
            }
            self.near[j] = f * e.area / total;
            self.near_list.push(j as u32);
        }
    }

    /// Puts the near-field factors in `near`/`near_list` into the row in place of the hemicube's.
    fn merge_near_field(&mut self, mut cov: Coverage) -> Coverage {
        let all = self.settings.form_factors == FormFactors::Raycast;
        // Hemicube entries of near receivers give way to the exact ones.
        let near = &self.near;
        self.row.retain(|&(j, _)| near[j as usize] < 0.0);
        for &j in &self.near_list {
            let f = std::mem::replace(&mut self.near[j as usize], -1.0);
            if f > 0.0 {
                self.row.push((j, f));
            }
        }
        let landed: f64 = self.row.iter().map(|e| e.1).sum();
        if all {
            // Raycast: no hemicube; what the row leaves over escapes, and it never exceeds all.
            if landed > 1.0 {
                self.row.iter_mut().for_each(|e| e.1 /= landed);
            }
            cov.elements = landed.min(1.0);
            cov.escaped = 1.0 - cov.elements;
        } else if landed > 0.0 {
            // The near field moves light between receivers but not in or out of the row: the total
            // that lands stays what the hemicube saw (its pixels tile the hemisphere exactly), so a
            // closed room stays closed and no shot creates or loses energy.
            let k = cov.elements / landed;
            self.row.iter_mut().for_each(|e| e.1 *= k);
        }
        cov
    }

    /// Recomputes the unshot total exactly (it is kept incrementally).
    pub fn unshot_total(&self) -> Rgb {
        self.unshot.iter().fold(Rgb::ZERO, |a, &b| a + b)
    }

    pub fn solution(&self, stop: StopReason) -> Solution {
        Solution {
            radiosity: self.radiosity.clone(),
            unshot: self.unshot.clone(),
            progress: self.progress(),
            stop,
            energy: self.energy,
            ambient: self.ambient(),
        }
    }
}
