//! Progressive refinement radiosity (Cohen, Chen, Wallace & Greenberg 1988), in power form.
//!
//! Every element starts with its emission as unshot radiosity. Each shot picks the shooter with the
//! most unshot **power** `ΔΦ_i = ΔB_i A_i` (channel sum), asks a form-factor row source
//! ([`crate::formfactor`]) for the row `F_ij`, and gives each receiving element `ΔΦ_j = ρ_j ΔΦ_i
//! F_ij`, added to both its radiosity (`B_j += ΔΦ_j / A_j`) and the unshot power of its patch. This
//! is the seed's update `ΔB_j = ρ_j ΔB_i F_ij A_i/A_j` (reciprocity `F_ji = F_ij A_i / A_j`)
//! multiplied through by `A_j`, which never divides by a tiny area to form a factor: since every
//! row sums to at most 1, no shot can hand out more power than it shoots — energy is never created,
//! whatever the aliasing.
//!
//! Shooters are patches (groups of a few coplanar elements, [`crate::mesh::Patch`]) while elements
//! receive: substructuring (Cohen, Greenberg, Immel & Brock 1986). Shots scale with the patch count,
//! the picture with the element count. With one element per patch this is plain element shooting.
//! Point lights shoot first, once each, then each sun and the sky, once each: their power is what
//! they deliver, which joins the emitted power when they shoot (until then the solve is not
//! converged, whatever the rest holds).
//!
//! What is left here is what every row source shares: choosing the shooter and the point it
//! shoots from, overshooting, the one update of radiosity, unshot power and the energy ledger
//! ([`Solver::distribute`]), the ambient term and the stop conditions.
//!
//! Only one row of `F` exists at a time (O(N) memory). Energy is accumulated in f64. The loop stops
//! when the unshot power falls below `threshold` × the emitted power, at a shot limit, at a time
//! limit, when cancelled, or when a power stops being finite, and says which. Results depend only on
//! the inputs: the shooter is the first maximum in element order and every sum runs in a fixed
//! order.
//!
//! The ambient term (Cohen et al. 1988) makes unconverged states displayable: the unshot power
//! `U` is bounced with the area-mean reflectance, so that `f U / (1 − f ρ̄)` more power (W) will
//! land, where `f` is the measured fraction of shot power that landed on elements (an open scene
//! loses the rest). Cohen et al. spread it evenly: `H_amb = f U / A / (1 − f ρ̄)` (W/m²). Where it
//! lands is better told by where reflected light has been landing: a block face that sees only
//! dim surfaces gets a small share of what is still to come, and the even spread showed it a few
//! per cent too bright once most light was shot. So the display adds `(1 − β) H_amb + β H_j` per
//! channel, where `H_j` spreads the same power as the landings so far did: the first landing of
//! the emitters' unshot power `f U_e` as their shots have landed, and the first landing of the
//! rest `f (U − U_e)` and every later bounce `f U / (1 − f ρ̄) − f U` as shots of reflected light
//! have (`H_j = Σ P_s Φ_sj / (A_j Σ_k Φ_sk)` over the two shapes `s`, with `Φ_sj` the power that
//! shots of that kind brought to `j`). Both agree in total; the shaped one rests on the few shots
//! made early on, so `β` grows as the solve converges ([`ambient_shape`]).

use crate::cancel::{CancelToken, Interrupt, Interrupted};
use crate::color::{Irradiance, Power, Radiosity, Rgb};
use crate::formfactor::point::{light_solid_angle, PointLightRows};
use crate::formfactor::sky::SkyRows;
use crate::formfactor::sun::SunRows;
use crate::formfactor::{Coverage, FormFactors, LightShot, PatchShot, Resolution, Row, RowSource, SkyShot, SunShot};
use crate::mesh::PatchId;
use crate::model::Model;
use glam::DVec3;
use std::time::{Duration, Instant};

/// Default stopping threshold: unshot power below 1 % of the emitted power. The ambient term covers
/// the rest for display (README, "Accuracy" and "Benchmark", for what going further buys).
pub const DEFAULT_THRESHOLD: f64 = 1e-2;
/// How much of the ambient term follows where reflected light has landed rather than spreading
/// evenly (see the module docs), given the unshot fraction `u`: `β = 1 − 3u`, clamped to `0..=1`.
/// The slope comes from the Cornell box at four stages of one solve, against the path tracer
/// (README, "Accuracy"; the shape of reflected light alone): the best `β` was about 0.25 at 25 %
/// unshot, 0.5–0.75 at 5 %, 0.75–1 at 2 % and 1 at the default threshold.
pub fn ambient_shape(unshot_fraction: f64) -> f64 {
    (1.0 - 3.0 * unshot_fraction).clamp(0.0, 1.0)
}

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
    /// instead of lining up into patterns (Chen's rad.c does the rotation). Off: every shot looks
    /// from the shooter's centroid in a fixed frame.
    pub randomize: bool,
    /// Seed of the rotations and eye positions; the same seed gives the same result.
    pub seed: u64,
    /// Overshooting factor ω (Feda & Purgathofer 1992): each shot hands out ω × the unshot power.
    /// `None` picks ω from the area-mean reflectance ρ̄ as [`overshoot_for`]; `Some(1.0)` is plain
    /// shooting.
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

/// Default [`SolverSettings::weak_shot`]. Most shots of a solve carry little power (on the Cornell
/// box, after the first few hundred shots almost every one is under this fraction). A weak shot's aliasing is as large per pixel but weighted by its small power, and the
/// per-shot random rotation turns it into noise that averages over the many such shots, so the
/// image error does not change while the solve takes about three quarters of the time (README,
/// "Benchmark").
pub const DEFAULT_WEAK_SHOT: f64 = 1e-3;

/// Default [`SolverSettings::strong_shot`]. The few shots that carry most of the light (the
/// emitters' and the first bounces') decide most of the picture, and their aliasing does not
/// average out over many shots the way the weak shots' does: a receiver smaller than a pixel's
/// footprint gets none or a whole pixel of the light's power. Rendering them at 2R costs four times
/// the pixels for a few dozen shots (README, "Accuracy").
pub const DEFAULT_STRONG_SHOT: f64 = 5e-3;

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

/// The overshooting factor chosen from the area-mean reflectance ρ̄ (mean of the channels):
/// `ω = 1 + 0.6 ρ̄²` — 1.15 at ρ̄ = 0.5, 1.54 at 0.95. On a closed 384-patch cube shot to 1 %
/// unshot, the ω with the fewest shots was 1.2 at ρ = 0.5, 1.4 at 0.8 and 1.6 at 0.95, and 1.8
/// was worse than plain shooting in every case: the fit stays just below those optima.
pub fn overshoot_for(mean_reflectance: Rgb) -> f64 {
    let r = (mean_reflectance.r + mean_reflectance.g + mean_reflectance.b) / 3.0;
    1.0 + 0.6 * r * r
}

/// A converged solve goes on shooting back negative unshot power (left by overshooting) until what
/// is left of it is below this fraction of the stopping threshold (× the emitted power): a
/// receiver's error from it is at most that fraction of the emitted power it saw.
const SETTLED: f64 = 0.1;

/// Eyes are placed in the shooter's triangle shrunk by this factor about its centroid, keeping them
/// well clear of neighbouring walls (an eye nearer a wall than the near plane would see through it).
const JITTER_SHRINK: f64 = 0.8;

/// Elements whose normals are within about 1° of their patch's count as coplanar with it.
const COPLANAR_COS: f64 = 0.99985;

/// Whether every element of patch `p` is coplanar with it ([`COPLANAR_COS`]): then the patch's
/// normal is the one to shoot along, wherever the eye sits on it.
fn is_flat(mesh: &crate::mesh::Mesh, p: PatchId) -> bool {
    let normal = mesh.patches[p.index()].normal;
    mesh.patch_members(p).iter().all(|&e| mesh.elements[e as usize].normal.dot(normal) > COPLANAR_COS)
}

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
    /// A power stopped being finite (the scene's light values overflow f64): the solution is
    /// meaningless and the job fails.
    NotFinite,
}

impl StopReason {
    pub const ALL: [StopReason; 5] = [
        StopReason::Converged,
        StopReason::MaxShots,
        StopReason::TimeLimit,
        StopReason::Cancelled,
        StopReason::NotFinite,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::Converged => "converged",
            StopReason::MaxShots => "max_shots",
            StopReason::TimeLimit => "time_limit",
            StopReason::Cancelled => "cancelled",
            StopReason::NotFinite => "not_finite",
        }
    }

    pub fn parse(s: &str) -> Option<StopReason> {
        StopReason::ALL.into_iter().find(|r| r.as_str() == s)
    }
}

/// Where the power went so far, W per channel. Invariant (checked in tests):
/// `emitted = absorbed + escaped + unshot` to rounding.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Energy {
    /// Σ E_i A_i plus the lights' power.
    pub emitted: Power,
    /// Total power shot.
    pub shot: Power,
    /// Reflected on into receivers' unshot power.
    pub reflected: Power,
    /// Landed and absorbed (1 − ρ of what elements received, plus all that hit non-radiating backs).
    pub absorbed: Power,
    /// Left the scene.
    pub escaped: Power,
    /// Still unshot.
    pub unshot: Power,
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

/// Watches a solve, on the thread that runs it (a worker of the current rayon pool).
pub trait Observer: Send {
    /// When a run starts, before its first shot (the emission-only state is a picture too).
    fn on_start(&mut self, _solver: &Solver<'_>) {}
    /// After every shot, with the solver in a consistent state.
    fn on_shot(&mut self, _solver: &Solver<'_>) {}
    /// The job's solve continues on `model` (adaptive meshing moves to each refined mesh, then to
    /// the final one): the shots that follow are of this model.
    fn on_model(&mut self, _model: &std::sync::Arc<Model>) {}
}

/// An observer that does nothing.
pub struct Quiet;
impl Observer for Quiet {}

/// What a finished (or stopped) solve leaves.
#[derive(Clone, Debug)]
pub struct Solution {
    /// Per element, W/m².
    pub radiosity: Vec<Radiosity>,
    pub progress: Progress,
    pub stop: StopReason,
    pub energy: Energy,
    /// Irradiance added by the ambient term for display, W/m²: its mean over the elements' area.
    pub ambient: Irradiance,
}

/// A solver over one model. Hold it to step, observe and snapshot; the model is not changed.
pub struct Solver<'m> {
    model: &'m Model,
    settings: SolverSettings,
    /// The row source patches shoot through, and the point lights'.
    patch_rows: Box<dyn for<'a> RowSource<PatchShot<'a>> + 'm>,
    light_rows: PointLightRows,
    sun_rows: SunRows,
    sky_rows: SkyRows,
    /// Radiosity B_j per element, W/m².
    radiosity: Vec<Radiosity>,
    /// Unshot power ΔΦ_P per shooting patch, W.
    unshot: Vec<Power>,
    /// Power of each point light not yet shot (all of it until its one shot), W.
    light_unshot: Vec<Power>,
    /// Suns not shot yet, and whether the sky has yet to shoot (their power is not known before).
    sun_pending: Vec<bool>,
    sky_pending: bool,
    shots: u64,
    /// Times each patch has shot.
    patch_shots: Vec<u32>,
    /// Per-shot scratch: the row as (element, F), and the radiosity (channel sum) of each of the
    /// shooter's elements, 0 if unlit.
    row: Row,
    member_radiosity: Vec<f64>,
    /// Per patch and channel, how the patch's last shot positive in that channel looked ([`Aim`]);
    /// per element and channel, its share of that shot's power. A take-back of over-shot power in
    /// a channel reuses them.
    positive_aim: Vec<[Option<Aim>; 3]>,
    positive_spread: Vec<[f64; 3]>,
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
    /// The power and coverage of the last shot (its row is `row`).
    last: Option<(Power, Coverage)>,
    /// Per element, the power that shots of emitting patches ([`Landed::Direct`]) and of the rest
    /// ([`Landed::Reflected`]) brought to it so far (before its reflectance), W per channel: the
    /// ambient term's shapes. f32: a display estimate, and 24 bytes an element.
    landed: Vec<[[f32; 3]; 2]>,
    /// Per patch, whether a member emits.
    patch_emits: Vec<bool>,
}

/// How a patch shot looks: the solver's shot number it was drawn for (its identity), its eye (a
/// point of the patch and the normal there, metres), the hemicube's turn about the normal
/// (radians), its resolution, and the patch's power as spread over its members (W, channel sum).
#[derive(Clone, Copy, Debug)]
struct Aim {
    shot: u64,
    point: DVec3,
    normal: DVec3,
    turn: f64,
    resolution: Resolution,
    member_power: f64,
}

impl<'m> Solver<'m> {
    /// Sets up the solve: B = ΔB = E. `settings.hemicube` must be even and ≥ 2.
    pub fn new(model: &'m Model, settings: SolverSettings) -> Self {
        let mesh = &model.mesh;
        let radiosity: Vec<Radiosity> = mesh.elements.iter().map(|e| e.emission).collect();
        let mut unshot = vec![Power::ZERO; mesh.patches.len()];
        for e in &mesh.elements {
            unshot[e.patch.index()] += e.emission.over_area(e.area);
        }
        // A point light's power is I × the solid angle it lights: 4π, or its cone's (weighted).
        let light_unshot: Vec<Power> =
            model.lights.points.iter().map(|l| Power(l.intensity * light_solid_angle(l))).collect();
        let emitted = unshot.iter().chain(&light_unshot).fold(Power::ZERO, |a, &b| a + b);
        let total_area = mesh.element_area();
        let mean_reflectance = if total_area > 0.0 {
            mesh.elements.iter().fold(Rgb::ZERO, |a, e| a + e.reflectance * e.area) / total_area
        } else {
            Rgb::ZERO
        };
        let omega = settings.overshoot.unwrap_or_else(|| overshoot_for(mean_reflectance)).clamp(1.0, 1.9);
        let mut patch_emits = vec![false; mesh.patches.len()];
        for e in mesh.elements.iter().filter(|e| e.emission.sum() > 0.0) {
            patch_emits[e.patch.index()] = true;
        }
        Solver {
            model,
            patch_rows: settings.form_factors.source(model, settings.hemicube),
            light_rows: PointLightRows,
            sun_rows: SunRows::default(),
            sky_rows: SkyRows::default(),
            settings,
            radiosity,
            unshot,
            light_unshot,
            sun_pending: vec![true; model.lights.suns.len()],
            sky_pending: model.lights.sky.is_some(),
            shots: 0,
            patch_shots: vec![0; mesh.patches.len()],
            row: Row::new(),
            member_radiosity: Vec::new(),
            positive_aim: vec![[None; 3]; mesh.patches.len()],
            positive_spread: vec![[0.0; 3]; mesh.elements.len()],
            energy: Energy { emitted, unshot: emitted, ..Energy::default() },
            landed_scalar: 0.0,
            shot_scalar: 0.0,
            emitted_scalar: emitted.sum(),
            omega,
            total_area,
            mean_reflectance,
            elapsed: Duration::ZERO,
            max_row_sum: 0.0,
            last: None,
            landed: vec![[[0.0; 3]; 2]; mesh.elements.len()],
            patch_emits,
        }
    }

    pub fn model(&self) -> &'m Model {
        self.model
    }

    /// Current radiosity per element, W/m² (without the ambient term).
    pub fn radiosity(&self) -> &[Radiosity] {
        &self.radiosity
    }

    pub fn energy(&self) -> Energy {
        self.energy
    }

    pub fn max_row_sum(&self) -> f64 {
        self.max_row_sum
    }

    /// The last shot, for checks that recompute what each receiver should have got.
    pub fn last_shot(&self) -> Option<LastShot<'_>> {
        self.last.map(|(power, coverage)| LastShot { power, coverage, row: &self.row })
    }

    /// The unshot power of each shooting patch, W.
    pub fn unshot(&self) -> &[Power] {
        &self.unshot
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
    /// Before a sun or the sky has shot, light of unknown power is still to come: with nothing
    /// else emitted, all of it is unshot.
    fn unshot_fraction(&self) -> f64 {
        if self.emitted_scalar > 0.0 {
            self.unshot.iter().chain(&self.light_unshot).map(|u| u.abs_sum()).sum::<f64>() / self.emitted_scalar
        } else if self.daylight_pending() {
            1.0
        } else {
            0.0
        }
    }

    /// Whether a sun or the sky has yet to shoot.
    fn daylight_pending(&self) -> bool {
        self.sky_pending || self.sun_pending.contains(&true)
    }

    /// The over-relaxation factor ω in use (1 = plain shooting).
    pub fn overshoot(&self) -> f64 {
        self.omega
    }

    /// Irradiance the ambient term adds, W/m² per channel: its mean over the elements' area (the
    /// display spreads it by [`ambient_shape`]).
    pub fn ambient(&self) -> Irradiance {
        if self.total_area <= 0.0 {
            return Irradiance::ZERO;
        }
        let f = self.landed_fraction();
        // A closed scene whose every surface reflects a channel fully has no finite bounce sum;
        // capping it at a million interreflections keeps the display finite (and 0 × ∞ from NaN).
        let bounce = self.mean_reflectance.map(|r| 1.0 / (1.0 - f * r).max(1e-6));
        Irradiance(self.energy.unshot.0 * bounce * (f / self.total_area))
    }

    /// Fraction of shot power that lands on elements; before any shot a closed scene is assumed.
    fn landed_fraction(&self) -> f64 {
        if self.shot_scalar > 0.0 {
            (self.landed_scalar / self.shot_scalar).clamp(0.0, 1.0)
        } else {
            1.0
        }
    }

    /// Radiosity for display: `B_j + ρ_j H_j`, with `H_j` the ambient term's irradiance at `j`
    /// (module docs); the stored B is not changed.
    pub fn display_radiosity(&self) -> Vec<Radiosity> {
        let amb = self.ambient().0;
        let beta = ambient_shape(self.unshot_fraction());
        // The power still to land (W), split by the shape it lands in: the emitters' unshot power
        // lands first where their shots did; the rest, and every bounce after, where reflected
        // light did.
        let f = self.landed_fraction();
        let to_land = amb * self.total_area;
        let emitters = self.unshot.iter().zip(&self.patch_emits).filter(|e| *e.1).fold(Power::ZERO, |a, e| a + *e.0);
        let direct = emitters.0 * f;
        let parts = [direct, to_land - direct];
        // Take-backs can leave a tally a rounding below zero; it then gets no share.
        let tally = |e: &[[f32; 3]; 2], s: usize| Rgb::from_array(e[s].map(|c| f64::from(c).max(0.0)));
        let mut totals = [Rgb::ZERO; 2];
        for e in &self.landed {
            for (s, t) in totals.iter_mut().enumerate() {
                *t += tally(e, s);
            }
        }
        // Per shape and channel, W/m² per W landed; a part whose shape has no landings yet is
        // spread evenly instead.
        let per_landed = [0, 1].map(|s| parts[s].zip(totals[s], |p, t| if t > 0.0 { beta * p / t } else { 0.0 }));
        let unlanded =
            |s: usize| parts[s].zip(totals[s], |p, t| if t > 0.0 { 0.0 } else { beta * p / self.total_area });
        let even = amb * (1.0 - beta) + unlanded(0) + unlanded(1);
        // Overshooting can leave a value briefly below its final one; never show light below zero.
        self.radiosity
            .iter()
            .zip(&self.model.mesh.elements)
            .zip(&self.landed)
            .map(|((&b, e), landed)| {
                let shaped = if e.area > 0.0 {
                    (per_landed[0] * tally(landed, 0) + per_landed[1] * tally(landed, 1)) / e.area
                } else {
                    Rgb::ZERO
                };
                (b + Irradiance(even + shaped).reflected(e.reflectance)).map(|c| c.max(0.0))
            })
            .collect()
    }

    /// Recomputes the unshot total exactly (it is kept incrementally).
    pub fn unshot_total(&self) -> Power {
        self.unshot.iter().chain(&self.light_unshot).fold(Power::ZERO, |a, &b| a + b)
    }

    pub fn solution(&self, stop: StopReason) -> Solution {
        Solution {
            radiosity: self.radiosity.clone(),
            progress: self.progress(),
            stop,
            energy: self.energy,
            ambient: self.ambient(),
        }
    }

    /// What shoots next: a point light not yet shot, a sun, the sky, else the patch with the most
    /// unshot power (the first maximum of |ΔΦ|, so results do not depend on timing). `Err` when
    /// some power is not finite: no choice is meaningful then.
    fn pick_shooter(&self) -> Result<Option<Shooter>, StopReason> {
        if let Some(k) = self.light_unshot.iter().position(|u| u.sum() > 0.0) {
            return Ok(Some(Shooter::Light(k)));
        }
        if let Some(k) = self.sun_pending.iter().position(|&p| p) {
            return Ok(Some(Shooter::Sun(k)));
        }
        if self.sky_pending {
            return Ok(Some(Shooter::Sky));
        }
        let mut best = None;
        let mut best_power = 0.0;
        for (i, u) in self.unshot.iter().enumerate() {
            let p = u.abs_sum();
            if !p.is_finite() {
                return Err(StopReason::NotFinite);
            }
            if p > best_power {
                best_power = p;
                best = Some(Shooter::Patch(PatchId(i as u32)));
            }
        }
        Ok(best)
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

    /// Why the solve should stop before the next shot, if it should.
    fn stop_before_shot(&self, cancel: &CancelToken, past_deadline: &dyn Fn() -> bool) -> Option<StopReason> {
        if cancel.is_cancelled() {
            return Some(StopReason::Cancelled);
        }
        let unshot = self.unshot_fraction();
        if !(unshot.is_finite() && self.emitted_scalar.is_finite()) {
            return Some(StopReason::NotFinite);
        }
        if !self.daylight_pending() && (unshot <= self.settings.threshold || self.emitted_scalar <= 0.0) {
            return Some(StopReason::Converged);
        }
        if self.settings.max_shots.is_some_and(|m| self.shots >= m) {
            return Some(StopReason::MaxShots);
        }
        past_deadline().then_some(StopReason::TimeLimit)
    }

    fn run_shots(&mut self, cancel: &CancelToken, observer: &mut dyn Observer) -> StopReason {
        observer.on_start(self);
        let start = Instant::now() - self.elapsed;
        let deadline = self.settings.time_limit.map(|t| start + t);
        let past_deadline = || deadline.is_some_and(|d| Instant::now() >= d);
        loop {
            self.elapsed = start.elapsed();
            // Converged: what overshooting handed out in advance is taken back before the answer
            // stands (see `settle_shooter`).
            let shooter = match self.stop_before_shot(cancel, &past_deadline) {
                Some(StopReason::Converged) => match self.settle_shooter() {
                    // Settling is shooting too: the shot limit and the deadline hold for it.
                    Some(_) if self.settings.max_shots.is_some_and(|m| self.shots >= m) => return StopReason::MaxShots,
                    Some(_) if past_deadline() => return StopReason::TimeLimit,
                    Some(p) => Shooter::Settle(p),
                    None => return StopReason::Converged,
                },
                Some(stop) => return stop,
                None => match self.pick_shooter() {
                    Ok(Some(s)) => s,
                    Ok(None) => return StopReason::Converged,
                    Err(stop) => return stop,
                },
            };
            let interrupted = || interruption(cancel, &past_deadline).is_some();
            let result = match shooter {
                Shooter::Light(k) => self.shoot_light(k, &interrupted),
                Shooter::Sun(k) => self.shoot_sun(k, &interrupted),
                Shooter::Sky => self.shoot_sky(&interrupted),
                Shooter::Patch(p) => self.shoot_with(p, self.omega, &interrupted),
                Shooter::Settle(p) => self.shoot_with(p, 1.0, &interrupted),
            };
            self.elapsed = start.elapsed();
            if result.is_err() {
                // The shot stopped because one of the two said so, and neither takes it back.
                return interruption(cancel, &past_deadline).unwrap_or(StopReason::TimeLimit);
            }
            observer.on_shot(self);
        }
    }

    /// The pixel grid for a shot of `power` (channel sum, W): half for weak shots, double for
    /// strong ones.
    fn resolution_for(&self, power: f64) -> Resolution {
        if power < self.settings.weak_shot * self.emitted_scalar {
            Resolution::Half
        } else if self.settings.strong_shot > 0.0 && power > self.settings.strong_shot * self.emitted_scalar {
            Resolution::Double
        } else {
            Resolution::Full
        }
    }

    /// The patch holding the most negative unshot power, while the negative unshot power in all
    /// exceeds [`SETTLED`] × the threshold × the emitted power; `None` when settled.
    ///
    /// Overshooting (Feda & Purgathofer 1992) hands out ω ΔΦ and leaves (1 − ω) ΔΦ on the shooter
    /// to be shot back later. Once the positive unshot power is below the threshold, that negative
    /// remainder is light the receivers hold but should not (on two plates 1 m apart it left the
    /// receiver's mean radiosity measurably high at the defaults: `tests/it/accuracy.rs`). The
    /// ambient term cannot take it back, since it spreads a correction evenly where the excess sat
    /// exactly where the shooter's row put it. So the solve ends by shooting each such remainder
    /// back with ω = 1 (which cannot overshoot again): `Σ |ΔΦ|` only falls, since a shot of `−x`
    /// hands at most `ρ x` on, and the positive remainder is what the ambient term is for.
    fn settle_shooter(&self) -> Option<PatchId> {
        let mut negative = 0.0;
        let mut worst = None;
        let mut worst_power = 0.0;
        for (i, u) in self.unshot.iter().enumerate() {
            let p = u.sum();
            if p < 0.0 {
                negative -= p;
                if -p > worst_power {
                    worst_power = -p;
                    worst = Some(PatchId(i as u32));
                }
            }
        }
        (negative > SETTLED * self.settings.threshold * self.emitted_scalar).then_some(worst).flatten()
    }

    /// One shot from patch `p` (with the solver's overshooting). On interruption nothing is
    /// changed.
    ///
    /// Overshooting hands out `ω ΔΦ` and leaves `(1 − ω) ΔΦ` on the shooter, so a patch's unshot
    /// power goes negative in a channel when it was over-shot there. A take-back (the channels
    /// where `ΔΦ < 0`) looks exactly as the patch's last shot positive in that channel did — same
    /// eye, rotation, resolution and spread over the members, hence the same row — so it takes
    /// light back from the receivers in the proportions it was handed out: with ω < 2 it takes
    /// back less than that shot gave (`|ω (1 − ω) ΔΦ| < ω ΔΦ`), and no receiver's share from this
    /// patch goes below zero. A take-back through a freshly aimed row would, on a small receiver
    /// that the positive shot's pixels missed (the random rotation moves them). The positive and
    /// the negative channels of a mixed-sign unshot power therefore go in separate shots; this one
    /// takes back the channels that share the aim of the most negative channel, if any, or
    /// otherwise hands out the positive channels through a fresh aim.
    pub fn shoot(&mut self, p: PatchId, interrupted: Interrupt<'_>) -> Result<Coverage, Interrupted> {
        self.shoot_with(p, self.omega, interrupted)
    }

    /// One shot from patch `p` handing out `omega` × its unshot power.
    fn shoot_with(&mut self, p: PatchId, omega: f64, interrupted: Interrupt<'_>) -> Result<Coverage, Interrupted> {
        let i = p.index();
        let full = (self.unshot[i] * omega).to_array();
        let aims = self.positive_aim[i];
        let most_negative = (0..3)
            .filter_map(|c| aims[c].filter(|_| full[c] < 0.0).map(|aim| (c, aim)))
            .min_by(|a, b| full[a.0].total_cmp(&full[b.0]));
        let (aim, channels) = match most_negative {
            Some((c, aim)) => {
                let same = |k: usize| full[k] < 0.0 && aims[k].is_some_and(|a| a.shot == aim.shot);
                self.member_radiosity.clear();
                let spread = &self.positive_spread;
                self.member_radiosity.extend(self.model.mesh.patch_members(p).iter().map(|&e| spread[e as usize][c]));
                (aim, [same(0), same(1), same(2)])
            }
            None => {
                // Every channel is positive here, or negative with no positive shot before it (none
                // in a solve from non-negative emission).
                let channels = [true; 3];
                let aim = self.aim(p, Power(Rgb::from_array(full)));
                for c in (0..3).filter(|&c| full[c] > 0.0) {
                    for (&e, &b) in self.model.mesh.patch_members(p).iter().zip(&self.member_radiosity) {
                        self.positive_spread[e as usize][c] = b;
                    }
                    self.positive_aim[i][c] = Some(aim);
                }
                (aim, channels)
            }
        };
        let shot = Power(Rgb::from_array(std::array::from_fn(|c| if channels[c] { full[c] } else { 0.0 })));
        let patch_shot = PatchShot {
            patch: p,
            point: aim.point,
            normal: aim.normal,
            turn: aim.turn,
            resolution: aim.resolution,
            member_radiosity: &self.member_radiosity,
            member_power: aim.member_power,
        };
        let cov = self.patch_rows.fill(self.model, &patch_shot, &mut self.row, interrupted)?;
        self.unshot[i] -= shot;
        let kind = if self.patch_emits[i] { Landed::Direct } else { Landed::Reflected };
        self.distribute(shot, cov, Some(kind));
        self.count_landed(shot, cov);
        self.max_row_sum = self.max_row_sum.max(cov.elements);
        self.patch_shots[i] += 1;
        Ok(cov)
    }

    /// A fresh aim for a shot of `shot` from patch `p` (and `member_radiosity` filled for it).
    fn aim(&mut self, p: PatchId, shot: Power) -> Aim {
        let i = p.index();
        let [a, b, t] = shot_randoms(self.settings.seed, self.shots);
        let ((point, normal), turn) = if self.settings.randomize {
            // A patch's first shot (usually its strongest) looks from its power centre, the midpoint
            // rule; later shots from a point drawn by power, averaging the one-point error down.
            let eye = if self.patch_shots[i] == 0 { self.power_centroid(p) } else { self.power_sample(p, [a, b, t]) };
            (eye, t * std::f64::consts::TAU)
        } else {
            (self.power_centroid(p), 0.0)
        };
        let member_power = self.spread_over_members(p);
        let resolution = self.resolution_for(shot.sum().abs());
        Aim { shot: self.shots, point, normal, turn, resolution, member_power }
    }

    /// Fills `member_radiosity` with how patch `p`'s power is spread over its elements (radiosity
    /// channel sum of each lit element, 0 for the rest); returns the lit power Σ max(B A, 0).
    fn spread_over_members(&mut self, p: PatchId) -> f64 {
        let mesh = &self.model.mesh;
        let mut total = 0.0;
        self.member_radiosity.clear();
        for &e in mesh.patch_members(p) {
            let el = &mesh.elements[e as usize];
            let w = self.radiosity[e as usize].sum() * el.area;
            self.member_radiosity.push(if w > 0.0 { w / el.area } else { 0.0 });
            total += w.max(0.0);
        }
        total
    }

    /// One shot of point light `k`, exactly ([`crate::formfactor::point`]).
    pub fn shoot_light(&mut self, k: usize, interrupted: Interrupt<'_>) -> Result<Coverage, Interrupted> {
        let cov = self.light_rows.fill(self.model, &LightShot { light: k }, &mut self.row, interrupted)?;
        let shot = std::mem::take(&mut self.light_unshot[k]);
        self.distribute(shot, cov, None);
        self.count_landed(shot, cov);
        Ok(cov)
    }

    /// The one shot of sun `k`, exactly ([`crate::formfactor::sun`]): the power it delivers joins
    /// the emitted power and is handed out.
    pub fn shoot_sun(&mut self, k: usize, interrupted: Interrupt<'_>) -> Result<Coverage, Interrupted> {
        let cov = self.sun_rows.fill(self.model, &SunShot { sun: k }, &mut self.row, interrupted)?;
        self.sun_pending[k] = false;
        let shot = self.sun_rows.delivered();
        self.emit(shot);
        self.distribute(shot, cov, None);
        Ok(cov)
    }

    /// The one shot of the sky ([`crate::formfactor::sky`]), as [`Solver::shoot_sun`].
    pub fn shoot_sky(&mut self, interrupted: Interrupt<'_>) -> Result<Coverage, Interrupted> {
        let cov = self.sky_rows.fill(self.model, &SkyShot, &mut self.row, interrupted)?;
        self.sky_pending = false;
        let shot = self.sky_rows.delivered();
        self.emit(shot);
        self.distribute(shot, cov, None);
        Ok(cov)
    }

    /// Books light whose power became known at its shot (a sun's, the sky's) as emitted and unshot.
    fn emit(&mut self, power: Power) {
        self.energy.emitted += power;
        self.energy.unshot += power;
        self.emitted_scalar += power.sum();
    }

    /// Counts a shot of light the scene may lose (a patch's, a point light's) into the fraction of
    /// shot power that lands, which the ambient term assumes for the unshot power. The sun and the
    /// sky deliver only what lands by definition, so they would make an open scene look closed.
    fn count_landed(&mut self, shot: Power, cov: Coverage) {
        self.landed_scalar += (shot * cov.elements).sum();
        self.shot_scalar += shot.sum();
    }

    /// Hands `shot` (W) out along the current row, for every kind of shooter alike: receiver `j`
    /// keeps `ΔΦ_j = ρ_j shot F_j` as radiosity and as unshot power of its patch, and the ledger
    /// books what was shot, reflected on, absorbed (`(1 − ρ_j)` of what landed, and what hit
    /// non-radiating backs) and escaped. The shooter's own unshot power is the caller's to reduce.
    /// A patch's shot is also tallied per receiver, by `kind`, for the ambient term's shapes.
    fn distribute(&mut self, shot: Power, cov: Coverage, kind: Option<Landed>) {
        let (mesh, accel) = (&self.model.mesh, &self.model.accel);
        let mut reflected = Power::ZERO;
        for &(j, f) in &self.row {
            // A buried element (under a block, inside a solid) is seen by a hemicube only along its
            // rim, to rounding: what lands there is absorbed, so it never gains (or, from a
            // negative overshooting shot, loses) light it cannot show or pass on.
            if accel.is_buried(j) {
                continue;
            }
            let recv = &mesh.elements[j.index()];
            if let Some(kind) = kind {
                let tally = &mut self.landed[j.index()][kind as usize];
                for (t, p) in tally.iter_mut().zip((shot.0 * f).to_array()) {
                    *t += p as f32;
                }
            }
            let gained = shot.scaled(recv.reflectance) * f;
            self.radiosity[j.index()] += gained.per_area(recv.area);
            self.unshot[recv.patch.index()] += gained;
            reflected += gained;
        }
        let landed = shot * cov.elements;
        let e = &mut self.energy;
        e.shot += shot;
        e.reflected += reflected;
        e.escaped += shot * cov.escaped;
        e.absorbed += landed - reflected + shot * cov.occluders;
        e.unshot = e.unshot - shot + reflected;
        self.shots += 1;
        self.last = Some((shot, cov));
    }

    /// Where patch `p`'s power comes from: the centroid of its elements weighted by the power they
    /// have received (radiosity × area). A patch partly under a block holds no power under it, so it
    /// must not shoot from there (its hemicube would see only the block's inside and lose the shot).
    /// Falls back to the area centroid while nothing has been received.
    ///
    /// A patch of elements that are not coplanar (a cluster of a curved input mesh) instead looks
    /// from the centroid of its element nearest that point, along that element's normal: an eye
    /// floating off a curved cluster would near-clip the cluster's own close elements and see
    /// through the holes.
    fn power_centroid(&self, p: PatchId) -> (DVec3, DVec3) {
        let mesh = &self.model.mesh;
        let patch = &mesh.patches[p.index()];
        let members = mesh.patch_members(p);
        let mut sum = DVec3::ZERO;
        let mut weight = 0.0;
        for &e in members {
            let el = &mesh.elements[e as usize];
            let w = self.radiosity[e as usize].sum() * el.area;
            sum += el.centroid * w;
            weight += w;
        }
        let point = if weight > 0.0 { sum / weight } else { patch.centroid };
        if is_flat(mesh, p) {
            return (point, patch.normal);
        }
        let nearest = members
            .iter()
            .map(|&e| &mesh.elements[e as usize])
            .min_by(|a, b| a.centroid.distance_squared(point).total_cmp(&b.centroid.distance_squared(point)));
        nearest.map_or((point, patch.normal), |e| (e.centroid, e.normal))
    }

    /// A random point of patch `p`: an element drawn with probability ∝ its power, then a point of
    /// that element's inner part (shrunk about its centroid, so no eye sits on a wall's foot).
    fn power_sample(&self, p: PatchId, r: [f64; 3]) -> (DVec3, DVec3) {
        let mesh = &self.model.mesh;
        let patch = &mesh.patches[p.index()];
        let members = mesh.patch_members(p);
        let power = |e: u32| self.radiosity[e as usize].sum() * mesh.elements[e as usize].area;
        let total: f64 = members.iter().map(|&e| power(e)).sum();
        // Nothing received yet (or NaN): the area centroid.
        let has_power = total > 0.0;
        if !has_power {
            return (patch.centroid, patch.normal);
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
        (el.centroid + (q - el.centroid) * JITTER_SHRINK, if is_flat(mesh, p) { patch.normal } else { el.normal })
    }
}

/// Which of the ambient term's shapes a patch's shot lands in.
#[derive(Clone, Copy, Debug)]
enum Landed {
    /// A shot of a patch with an emitting member.
    Direct = 0,
    /// A shot of a patch that emits nothing: reflected light.
    Reflected = 1,
}

/// The last shot a solver made: the power it handed out (W), where that went, and its row.
#[derive(Clone, Copy, Debug)]
pub struct LastShot<'a> {
    pub power: Power,
    pub coverage: Coverage,
    pub row: &'a [(crate::mesh::ElementId, f64)],
}

/// What shoots: a patch; a point light, a sun or the sky not shot yet; or a patch taking back what
/// overshooting handed out in advance (after convergence, without overshooting).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Shooter {
    Patch(PatchId),
    Light(usize),
    Settle(PatchId),
    Sun(usize),
    Sky,
}

/// Why a shot in progress must stop now, if it must: a cancellation, else a passed deadline.
fn interruption(cancel: &CancelToken, past_deadline: &dyn Fn() -> bool) -> Option<StopReason> {
    if cancel.is_cancelled() {
        Some(StopReason::Cancelled)
    } else {
        past_deadline().then_some(StopReason::TimeLimit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::Radiance;
    use crate::mesh::MeshSettings;
    use crate::scene::{Material, Scene};
    use glam::Vec3;
    use std::f64::consts::PI;

    /// The largest channel of `|a − b|`.
    fn off(a: Rgb, b: Rgb) -> f64 {
        (a - b).map(f64::abs).max_channel()
    }

    /// The formula and the figures its doc comment gives.
    #[test]
    fn the_ambient_shape_and_the_overshoot_factor_are_their_formulas() {
        for (u, beta) in
            [(-0.01, 1.0), (0.0, 1.0), (0.01, 0.97), (0.1, 0.7), (0.25, 0.25), (1.0 / 3.0, 0.0), (0.5, 0.0)]
        {
            assert!((ambient_shape(u) - beta).abs() < 1e-12, "u = {u}: {}", ambient_shape(u));
        }
        for (rho, omega) in [(Rgb::ZERO, 1.0), (Rgb::new(0.3, 0.5, 0.7), 1.15), (Rgb::splat(0.95), 1.5415)] {
            assert!((overshoot_for(rho) - omega).abs() < 1e-12, "{rho:?}: {}", overshoot_for(rho));
        }
    }

    /// The parallelogram `o + [0, 1] u + [0, 1] v` of material `m`, facing `u × v`.
    fn quad(s: &mut Scene, m: usize, o: Vec3, u: Vec3, v: Vec3) {
        s.add_surface("q", m, vec![o, o + u, o + u + v, o + v], vec![[0, 1, 2], [0, 2, 3]]).unwrap();
    }

    /// Two facing unit plates, one emitting `emission` (radiance), one grey.
    fn plates(emission: f64) -> Model {
        let mut s = Scene::new();
        let light = s.add_material(Material { emission: Radiance(Rgb::splat(emission)), ..Material::gltf_default() });
        let grey = s.add_material(Material::gltf_default());
        quad(&mut s, light, Vec3::ZERO, Vec3::X, Vec3::Y);
        quad(&mut s, grey, Vec3::Z, Vec3::Y, Vec3::X);
        Model::of(&s, &MeshSettings::new(64))
    }

    /// A patch's power as spread over its members: each member's radiosity channel sum (0 where
    /// it holds none or less), their total Σ max(B A, 0), and the eye at the power centroid.
    /// (Emitters shoot element by element, so the patch is a grey one.)
    #[test]
    fn a_patch_s_power_is_spread_over_its_members_and_aimed_from_its_centroid() {
        let mut s = Scene::new();
        let grey = s.add_material(Material::gltf_default());
        quad(&mut s, grey, Vec3::ZERO, Vec3::X, Vec3::Y);
        let model = Model::of(&s, &MeshSettings { elements_per_patch: 8, ..MeshSettings::new(128) });
        let mesh = &model.mesh;
        let mut solver = Solver::new(&model, SolverSettings::default());
        let p = PatchId(0);
        let members = mesh.patch_members(p).to_vec();
        assert!(members.len() >= 3, "{} members", members.len());
        assert_eq!(solver.spread_over_members(p), 0.0);
        assert!(solver.member_radiosity.len() == members.len() && solver.member_radiosity.iter().all(|&b| b == 0.0));
        // With no power to weight them, the eye is the patch's centroid.
        let patch = &mesh.patches[p.index()];
        assert_eq!(solver.power_centroid(p), (patch.centroid, patch.normal));
        // One member lit, one negative (over-shot), the rest dark.
        for (k, &e) in members.iter().enumerate() {
            solver.radiosity[e as usize] = Radiosity(Rgb::splat([2.0, -1.0, 0.0][k.min(2)]));
        }
        let first = &mesh.elements[members[0] as usize];
        let total = solver.spread_over_members(p);
        assert!((total - 6.0 * first.area).abs() < 1e-12, "{total}");
        assert_eq!(solver.member_radiosity[..3], [6.0, 0.0, 0.0]);
        // The eye: the centroid weighted by B A, here the one lit member's less the negative one's.
        let second = &mesh.elements[members[1] as usize];
        let (w1, w2) = (6.0 * first.area, -3.0 * second.area);
        let want = (first.centroid * w1 + second.centroid * w2) / (w1 + w2);
        let (eye, normal) = solver.power_centroid(p);
        assert!(eye.distance(want) < 1e-12 && normal == mesh.patches[p.index()].normal, "{eye} against {want}");
    }

    /// A patch that is not flat shoots from its member nearest the power centroid, along that
    /// member's normal, not from the centroid (which floats off the surface): a shallow valley of
    /// two slopes 0.2 m per m (11°), folded at x = 0.375 m, of more input triangles than the
    /// budget, so clustered into patches (cells 0.5 m wide) of which some span the fold; the
    /// others are flat and shoot along their own normal.
    #[test]
    fn a_patch_that_is_not_flat_shoots_from_its_member_nearest_the_centroid() {
        let mut s = Scene::new();
        let m = crate::formfactor::tests::grey(&mut s);
        let n = 8u32;
        let at = |i: u32, j: u32| {
            let x = i as f32 / n as f32;
            Vec3::new(x, j as f32 / n as f32, 0.2 * (x - 0.375).abs())
        };
        let positions = (0..=n).flat_map(|i| (0..=n).map(move |j| at(i, j))).collect();
        let triangles = (0..n)
            .flat_map(|i| (0..n).map(move |j| i * (n + 1) + j))
            .flat_map(|a| [[a, a + n + 1, a + n + 2], [a, a + n + 2, a + 1]])
            .collect();
        s.add_surface("valley", m, positions, triangles).unwrap();
        let model = Model::of(&s, &MeshSettings { elements_per_patch: 16, ..MeshSettings::new(64) });
        let mesh = &model.mesh;
        let mut solver = Solver::new(&model, SolverSettings::default());
        solver.radiosity.iter_mut().for_each(|b| *b = Radiosity(Rgb::ONE));
        // Whether the members' normals stray from the patch's by more than `cos`.
        let strays = |p: PatchId, cos: f64| {
            let normal = mesh.patches[p.index()].normal;
            mesh.patch_members(p).iter().any(|&e| mesh.elements[e as usize].normal.dot(normal) < cos)
        };
        let bent: Vec<PatchId> = (0..mesh.patches.len() as u32).map(PatchId).filter(|&p| strays(p, 0.999)).collect();
        assert!(!bent.is_empty(), "no patch spans the fold");
        for p in bent {
            let members = mesh.patch_members(p);
            let area: f64 = members.iter().map(|&e| mesh.elements[e as usize].area).sum();
            let centroid = members
                .iter()
                .map(|&e| mesh.elements[e as usize].centroid * mesh.elements[e as usize].area)
                .sum::<DVec3>()
                / area;
            let nearest = members
                .iter()
                .map(|&e| &mesh.elements[e as usize])
                .min_by(|a, b| a.centroid.distance_squared(centroid).total_cmp(&b.centroid.distance_squared(centroid)))
                .expect("members");
            assert_eq!(solver.power_centroid(p), (nearest.centroid, nearest.normal));
        }
        let flat = (0..mesh.patches.len() as u32).map(PatchId).find(|&p| !strays(p, 1.0 - 1e-9));
        let flat = flat.expect("a patch on one slope");
        assert_eq!(solver.power_centroid(flat).1, mesh.patches[flat.index()].normal);
    }

    /// The factor in use is the one asked for, or without one the scene's: more than 1 for the
    /// plates, both of glTF's default white (ρ = [`crate::scene::MAX_REFLECTANCE`]).
    #[test]
    fn the_overshoot_in_use_is_the_one_asked_for_or_the_scene_s() {
        let model = plates(1.0);
        let omega =
            |overshoot| Solver::new(&model, SolverSettings { overshoot, ..SolverSettings::default() }).overshoot();
        assert_eq!(omega(Some(1.3)), 1.3);
        assert_eq!(omega(Some(1.0)), 1.0);
        let area: f64 = model.mesh.elements.iter().map(|e| e.area).sum();
        let rho = model.mesh.elements.iter().fold(Rgb::ZERO, |a, e| a + e.reflectance * e.area) / area;
        assert!(omega(None) > 1.0 && omega(None) == overshoot_for(rho).clamp(1.0, 1.9), "{}", omega(None));
    }

    /// Settling is shooting: a shot limit that falls among the take-backs of over-shot power (the
    /// positive unshot power already below the threshold) stops the solve there, as anywhere else.
    #[test]
    fn the_shot_limit_holds_while_settling() {
        let model = plates(1.0);
        let settings = SolverSettings { hemicube: 16, ..SolverSettings::default() };
        let mut free = Solver::new(&model, settings.clone());
        assert_eq!(free.run(&CancelToken::new(), &mut Quiet), StopReason::Converged);
        let mut settling = 0;
        for m in free.shots.saturating_sub(20)..free.shots {
            let mut s = Solver::new(&model, SolverSettings { max_shots: Some(m), ..settings.clone() });
            assert_eq!(s.run(&CancelToken::new(), &mut Quiet), StopReason::MaxShots, "limit {m}");
            assert_eq!(s.shots, m);
            if s.unshot_fraction() <= settings.threshold && s.settle_shooter().is_some() {
                settling += 1;
            }
        }
        assert!(settling > 0, "the last of {} shots settle nothing", free.shots);
    }

    /// A later shot's eye lies in a member drawn with probability ∝ its power `B A` (and inside it).
    #[test]
    fn shot_eyes_are_drawn_by_power() {
        let model = plates(1.0);
        let mesh = &model.mesh;
        let mut solver = Solver::new(&model, SolverSettings::default());
        let p = (0..mesh.patches.len() as u32).map(PatchId).max_by_key(|&p| mesh.patch_members(p).len()).unwrap();
        let members = mesh.patch_members(p).to_vec();
        assert!(members.len() >= 3, "{} members", members.len());
        // Powers 1 : 2 : 3 : … over the members, whatever their areas.
        for (k, &e) in members.iter().enumerate() {
            solver.radiosity[e as usize] = Radiosity(Rgb::splat((k + 1) as f64 / mesh.elements[e as usize].area));
        }
        let within = |e: u32, q: DVec3| {
            let [a, b, c] = mesh.faces[mesh.elements[e as usize].face as usize].v.map(|v| mesh.positions[v as usize]);
            let n = (b - a).cross(c - a);
            [(a, b), (b, c), (c, a)].iter().all(|&(u, v)| (v - u).cross(q - u).dot(n) > 0.0)
        };
        let draws = 20_000;
        let mut hits = vec![0usize; members.len()];
        // Per member, Σ d and Σ |d|² of the eyes' offsets d from its centroid.
        let mut offsets = vec![(DVec3::ZERO, 0.0); members.len()];
        for i in 0..draws {
            let [a, b, t] = shot_randoms(7, i as u64);
            let (eye, _) = solver.power_sample(p, [a, b, t]);
            let k = members.iter().position(|&e| within(e, eye));
            let k = k.unwrap_or_else(|| panic!("draw {i}: {eye} is in no member"));
            hits[k] += 1;
            let d = eye - mesh.elements[members[k] as usize].centroid;
            offsets[k].0 += d;
            offsets[k].1 += d.length_squared();
        }
        let total = (members.len() * (members.len() + 1) / 2) as f64;
        for (k, &h) in hits.iter().enumerate() {
            let expected = draws as f64 * (k + 1) as f64 / total;
            // Five times √expected, which bounds a binomial count's standard deviation.
            assert!((h as f64 - expected).abs() < 5.0 * expected.sqrt() + 1.0, "member {k}: {h} vs {expected}");
            // Uniform over the (shrunk) member, the eyes average to its centroid: within five
            // standard errors of the mean.
            let (sum, squares) = offsets[k];
            let n = h as f64;
            let mean = sum / n;
            let error = (squares / n).sqrt() / n.sqrt();
            assert!(mean.length() < 5.0 * error, "member {k}: eyes average {mean} off its centroid ({error})");
        }
    }

    /// The published SplitMix64 sequences: from state 0, and from state 1234567.
    #[test]
    fn splitmix64_gives_the_reference_sequence() {
        const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;
        let from = |state: u64, k: u64| splitmix64(state.wrapping_add(k.wrapping_mul(GAMMA)));
        assert_eq!(
            [0, 1, 2].map(|k| from(0, k)),
            [0xE220_A839_7B1D_CDAF, 0x6E78_9E6A_A1B9_65F4, 0x06C4_5D18_8009_454F]
        );
        assert_eq!([0, 1].map(|k| from(1_234_567, k)), [6_457_827_717_110_365_317, 3_203_168_211_198_807_973]);
    }

    #[test]
    fn each_stop_reason_has_its_own_name() {
        let names = StopReason::ALL.map(StopReason::as_str);
        assert_eq!(names, ["converged", "max_shots", "time_limit", "cancelled", "not_finite"]);
        for r in StopReason::ALL {
            assert_eq!(StopReason::parse(r.as_str()), Some(r));
        }
        assert_eq!(StopReason::parse("xyzzy"), None);
    }

    /// A time limit that is not reached does not stop the solve.
    #[test]
    fn a_distant_time_limit_lets_the_solve_converge() {
        let model = plates(1.0);
        let settings =
            SolverSettings { hemicube: 16, time_limit: Some(Duration::from_secs(3600)), ..SolverSettings::default() };
        assert_eq!(Solver::new(&model, settings).run(&CancelToken::new(), &mut Quiet), StopReason::Converged);
    }

    /// Shots under `weak_shot` × the emitted power are drawn at half the resolution, shots over
    /// `strong_shot` × it at twice, the rest at the hemicube's own; 0 turns either off.
    #[test]
    fn a_shot_s_resolution_follows_its_share_of_the_emitted_power() {
        let model = plates(1.0);
        let (weak, strong) = (1e-3, 5e-3);
        let solver = Solver::new(&model, SolverSettings { weak_shot: weak, strong_shot: strong, ..Default::default() });
        let emitted = solver.emitted_scalar;
        assert!(emitted > 0.0);
        let at = |solver: &Solver, share: f64| solver.resolution_for(share * emitted);
        for (share, want) in [
            (0.5 * weak, Resolution::Half),
            (1.01 * weak, Resolution::Full),
            (0.99 * strong, Resolution::Full),
            (1.01 * strong, Resolution::Double),
            (1.0, Resolution::Double),
        ] {
            assert_eq!(at(&solver, share), want, "share {share}");
        }
        let off = Solver::new(&model, SolverSettings { weak_shot: 0.0, strong_shot: 0.0, ..Default::default() });
        for share in [1e-9, 0.5 * weak, 1.0] {
            assert_eq!(at(&off, share), Resolution::Full, "share {share}");
        }
    }

    /// Randomised shots turn their hemicubes by angles spread over the whole circle.
    #[test]
    fn shot_turns_cover_the_circle() {
        let model = plates(1.0);
        let mut solver = Solver::new(&model, SolverSettings::default());
        let p = PatchId(0);
        let shot = solver.unshot[0];
        let turns: Vec<f64> = (0..64)
            .map(|k| {
                solver.shots = k;
                solver.aim(p, shot).turn
            })
            .collect();
        assert!(turns.iter().all(|t| (0.0..std::f64::consts::TAU).contains(t)), "{turns:?}");
        let (lo, hi) = turns.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &t| (lo.min(t), hi.max(t)));
        assert!(hi - lo > 0.9 * std::f64::consts::TAU, "{lo} to {hi}");
    }

    /// What the display adds to the radiosity, `ρ (ambient spread by its shapes)`, adds up to the
    /// ambient irradiance over the whole area, `Σ_j A_j (B̃_j − B_j) = ρ A Ē` (one ρ everywhere):
    /// before any shot, while a shape has no landings yet, and later. On the open pair of plates,
    /// and on a dark floor under a point light and a faint emitter: the light's one shot leaves
    /// little unshot (so the shapes count) and lands in neither shape (a light's shot is not a
    /// patch's). No shot meets a non-radiating back, so what lands is what does not escape.
    #[test]
    fn the_display_adds_the_ambient_power_and_lands_what_does_not_escape() {
        let lit_floor = {
            let mut s = Scene::new();
            let dark = s.add_material(Material { reflectance: Rgb::splat(0.2), ..Material::gltf_default() });
            quad(&mut s, dark, Vec3::ZERO, Vec3::X, Vec3::Y);
            // A faint emitter facing the floor, which has not shot yet after the light.
            let glow = s.add_material(Material {
                reflectance: Rgb::splat(0.2),
                emission: Radiance(Rgb::splat(0.01)),
                ..Material::gltf_default()
            });
            quad(&mut s, glow, Vec3::new(0.4, 0.4, 0.5), Vec3::Y * 0.1, Vec3::X * 0.1);
            let mut model = Model::of(&s, &MeshSettings::new(64));
            model.lights.points.push(crate::scene::PointLight {
                node: crate::scene::Named { index: 0, name: None },
                position: Vec3::new(0.5, 0.5, 1.0),
                intensity: Rgb::ONE,
                spot: None,
            });
            model
        };
        for (name, model, shot_counts) in
            [("plates", plates(1.0), &[0, 1, 2, 5, 10][..]), ("lit floor", lit_floor, &[0, 1])]
        {
            let mesh = &model.mesh;
            let rho = mesh.elements[0].reflectance;
            assert!(mesh.elements.iter().all(|e| e.reflectance == rho));
            for &shots in shot_counts {
                let settings = SolverSettings { hemicube: 16, max_shots: Some(shots), ..Default::default() };
                let mut solver = Solver::new(&model, settings);
                solver.run(&CancelToken::new(), &mut Quiet);
                let added = solver
                    .display_radiosity()
                    .iter()
                    .zip(&solver.radiosity)
                    .zip(&mesh.elements)
                    .fold(Rgb::ZERO, |a, ((d, b), e)| a + (d.0 - b.0) * e.area);
                let want = solver.ambient().0 * rho * mesh.element_area();
                let at = format!("{name}, {shots} shots");
                assert!(want.sum() > 0.0, "{at}");
                assert!(off(added, want) < 1e-9 * want.max_channel(), "{at}: {added:?} vs {want:?}");
                let e = solver.energy();
                let landed = if shots == 0 { 1.0 } else { 1.0 - e.escaped.0.sum() / e.shot.0.sum() };
                assert!(shots == 0 || landed < 0.9, "{at}: the scene is open");
                assert!((solver.landed_fraction() - landed).abs() < 1e-12, "{at}");
                if name == "lit floor" && shots == 1 {
                    assert!(ambient_shape(solver.unshot_fraction()) > 0.5, "{at}: little is left unshot");
                }
            }
        }
    }

    /// A patch's shot tallies, per receiver, the power that landed on it before its reflectance,
    /// `Φ F_j = ΔB_j A_j / ρ_j` (the ambient term's shapes): an emitter's first shot as direct
    /// light, and nothing as reflected light yet.
    #[test]
    fn a_shot_tallies_what_landed_where() {
        let model = plates(1.0);
        let mut solver = Solver::new(&model, SolverSettings { hemicube: 16, max_shots: Some(1), ..Default::default() });
        solver.run(&CancelToken::new(), &mut Quiet);
        assert_eq!(solver.shots, 1);
        let mut landed = 0;
        for (j, e) in model.mesh.elements.iter().enumerate() {
            let gained = (solver.radiosity[j].0 - e.emission.0) * e.area;
            let want = gained.zip(e.reflectance, |g, r| g / r);
            let [direct, reflected] = solver.landed[j].map(Rgb::from_f32);
            assert!(off(direct, want) <= 1e-6 * want.max_channel(), "element {j}: {direct:?} vs {want:?}");
            assert_eq!(reflected, Rgb::ZERO);
            landed += usize::from(want.sum() > 0.0);
        }
        assert!(landed > 0);
    }

    /// The ledger books what the receivers hold: after some shots between the plates (nothing
    /// lands on a back, so no occluder term), what was reflected is Σ_j (B_j − E_j) A_j, what
    /// was absorbed is Σ_j (B_j − E_j) A_j (1 − ρ_j) / ρ_j, and what was shot is both plus what
    /// escaped; the unshot power is what was emitted less all three.
    #[test]
    fn the_ledger_books_what_the_receivers_hold() {
        let model = plates(1.0);
        let mut solver = Solver::new(&model, SolverSettings { hemicube: 16, max_shots: Some(5), ..Default::default() });
        solver.run(&CancelToken::new(), &mut Quiet);
        assert_eq!(solver.shots, 5);
        let (mut reflected, mut absorbed) = (Rgb::ZERO, Rgb::ZERO);
        for (j, e) in model.mesh.elements.iter().enumerate() {
            let gained = (solver.radiosity[j].0 - e.emission.0) * e.area;
            reflected += gained;
            absorbed += gained.zip(e.reflectance, |g, r| g * (1.0 - r) / r);
        }
        let e = solver.energy();
        let scale = e.emitted.0.max_channel();
        for (what, booked, held) in [
            ("reflected", e.reflected.0, reflected),
            ("absorbed", e.absorbed.0, absorbed),
            ("shot", e.shot.0, e.reflected.0 + e.absorbed.0 + e.escaped.0),
            ("unshot", e.unshot.0, e.emitted.0 - e.absorbed.0 - e.escaped.0),
        ] {
            assert!(off(booked, held) <= 1e-9 * scale, "{what}: booked {booked:?}, held {held:?}");
        }
        assert!(absorbed.min_channel() > 0.0 && e.escaped.0.min_channel() > 0.0);
        // The largest share of a shot that landed: at least the plates' mean factor (0.1998) and
        // at most the factor from the light's centre to the whole receiver (0.2394).
        let m = solver.max_row_sum();
        assert!((0.1998..=0.2394).contains(&m), "{m}");
    }

    /// A grey floor alone under a uniform sky of radiance L: one shot of the sky gives every element
    /// irradiance π L, so B = ρ π L; the ledger books the power that landed, shot and emitted.
    #[test]
    fn the_sky_s_shot_lights_an_open_floor() {
        let mut s = Scene::new();
        let grey = s.add_material(Material { reflectance: Rgb::splat(0.5), ..Material::gltf_default() });
        quad(&mut s, grey, Vec3::ZERO, Vec3::X, Vec3::Y);
        let mut model = Model::of(&s, &MeshSettings::new(32));
        model.lights.sky = Some(crate::scene::Sky::Uniform(Radiance(Rgb::ONE)));
        let mut solver = Solver::new(&model, SolverSettings::default());
        let cov = solver.shoot_sky(&|| false).unwrap();
        assert_eq!(cov.elements, 1.0);
        for b in solver.radiosity() {
            assert!(off(b.0, Rgb::splat(0.5 * PI)) < 1e-9, "{b:?}");
        }
        let e = solver.energy();
        let area = model.mesh.element_area();
        assert!(off(e.shot.0, Rgb::splat(PI * area)) < 1e-9, "{e:?}");
        assert_eq!(e.emitted, e.shot);
        assert!(off(e.reflected.0, Rgb::splat(0.5 * PI * area)) < 1e-9, "{e:?}");
    }

    /// What hits the back of a one-sided face is absorbed: a light shooting at a grey plate 1 m
    /// above it that faces away (up, like the light) lands nothing, reflects nothing, and books
    /// the share of its shot that the plate's back took (about the plates' factor, 0.2) as
    /// absorbed and the rest as escaped.
    #[test]
    fn what_hits_a_back_is_absorbed() {
        let mut s = Scene::new();
        let light = s.add_material(Material { emission: Radiance(Rgb::ONE), ..Material::gltf_default() });
        let grey = s.add_material(Material::gltf_default());
        quad(&mut s, light, Vec3::ZERO, Vec3::X, Vec3::Y);
        quad(&mut s, grey, Vec3::Z, Vec3::X, Vec3::Y);
        let model = Model::of(&s, &MeshSettings::new(64));
        let mut solver = Solver::new(&model, SolverSettings { hemicube: 16, max_shots: Some(1), ..Default::default() });
        solver.run(&CancelToken::new(), &mut Quiet);
        let last = solver.last_shot().expect("one shot");
        let (e, cov) = (solver.energy(), last.coverage);
        assert!(last.row.is_empty() && cov.elements == 0.0 && (0.15..0.25).contains(&cov.occluders), "{cov:?}");
        let scale = e.shot.0.max_channel();
        assert_eq!(e.reflected.0, Rgb::ZERO);
        assert!(off(e.absorbed.0, last.power.0 * cov.occluders) <= 1e-9 * scale, "{e:?}");
        assert!(off(e.escaped.0, last.power.0 * cov.escaped) <= 1e-9 * scale, "{e:?}");
        assert!(off(e.shot.0, e.absorbed.0 + e.escaped.0) <= 1e-9 * scale, "{e:?}");
    }

    /// A sun alone over a grey floor: nothing emits until the sun has shot, so the solve must not
    /// stop as converged before it; its one shot gives every element B = ρ E⊥ (straight down).
    #[test]
    fn a_sun_alone_shoots_before_the_solve_converges() {
        let mut s = Scene::new();
        let grey = s.add_material(Material { reflectance: Rgb::splat(0.5), ..Material::gltf_default() });
        quad(&mut s, grey, Vec3::ZERO, Vec3::X, Vec3::Y);
        let mut model = Model::of(&s, &MeshSettings::new(32));
        model.lights.suns.push(crate::scene::Sun {
            node: crate::scene::Named { index: 0, name: None },
            direction: glam::DVec3::NEG_Z,
            irradiance: crate::color::Irradiance(Rgb::splat(2.0)),
        });
        let mut solver = Solver::new(&model, SolverSettings::default());
        assert_eq!(solver.run(&CancelToken::new(), &mut Quiet), StopReason::Converged);
        assert!(solver.shots >= 1);
        for b in solver.radiosity() {
            assert!(off(b.0, Rgb::ONE) < 1e-9, "{b:?}");
        }
    }

    /// Plain shooting (ω = 1) leaves a shooter's channels at exactly zero; in a grey plate that
    /// is lit white by a black light and then only red by a red wall, green and blue stay at zero
    /// after its first shot. A zero channel is not a take-back of over-shot power: the solve goes
    /// on shooting the red and converges.
    #[test]
    fn a_channel_that_dies_out_does_not_stall_plain_shooting() {
        let mut s = Scene::new();
        let material = |reflectance: Rgb, emission: f64| Material {
            reflectance,
            emission: Radiance(Rgb::splat(emission)),
            ..Material::gltf_default()
        };
        let light = s.add_material(material(Rgb::ZERO, 1.0));
        let grey = s.add_material(material(Rgb::splat(0.5), 0.0));
        let red = s.add_material(material(Rgb::new(0.8, 0.0, 0.0), 0.0));
        quad(&mut s, light, Vec3::ZERO, Vec3::X, Vec3::Y);
        quad(&mut s, grey, Vec3::Z, Vec3::Y, Vec3::X);
        quad(&mut s, red, Vec3::new(-0.5, 0.0, 0.0), Vec3::Y, Vec3::Z);
        let model = Model::of(&s, &MeshSettings::new(64));
        let settings = SolverSettings {
            hemicube: 16,
            overshoot: Some(1.0),
            threshold: 1e-6,
            max_shots: Some(10_000),
            ..Default::default()
        };
        let mut solver = Solver::new(&model, settings);
        assert_eq!(solver.run(&CancelToken::new(), &mut Quiet), StopReason::Converged, "{} shots", solver.shots);
        let grey_patches = model.mesh.elements.iter().filter(|e| e.reflectance == Rgb::splat(0.5)).map(|e| e.patch);
        let zero = grey_patches
            .filter(|p| solver.patch_shots[p.index()] > 1 && solver.unshot[p.index()].0.to_array()[1..] == [0.0, 0.0])
            .count();
        assert!(zero > 0, "some grey patch shoots again with green and blue at zero");
    }

    /// Each seed draws its own numbers for every shot: no shot's three coincide with the same
    /// shot's under another seed, and they lie in [0, 1).
    #[test]
    fn each_seed_draws_its_own_shot_randoms() {
        for shot in 0..256 {
            let drawn: Vec<[f64; 3]> = (0..8).map(|seed| shot_randoms(seed, shot)).collect();
            assert!(drawn.iter().flatten().all(|r| (0.0..1.0).contains(r)), "shot {shot}: {drawn:?}");
            for (a, x) in drawn.iter().enumerate() {
                for (b, y) in drawn.iter().enumerate().skip(a + 1) {
                    assert!(x.iter().zip(y).all(|(p, q)| p != q), "shot {shot}: seeds {a} and {b} draw {x:?}, {y:?}");
                }
            }
        }
    }

    /// A shot in progress stops when the solve is cancelled or its deadline has passed, either
    /// one; a cancellation is named as such even past the deadline.
    #[test]
    fn a_shot_is_interrupted_by_a_cancellation_or_a_passed_deadline() {
        let (live, cancelled) = (CancelToken::new(), CancelToken::new());
        cancelled.cancel();
        for (cancel, past, want) in [
            (&live, false, None),
            (&live, true, Some(StopReason::TimeLimit)),
            (&cancelled, false, Some(StopReason::Cancelled)),
            (&cancelled, true, Some(StopReason::Cancelled)),
        ] {
            let at = format!("cancelled {}, past the deadline {past}", cancel.is_cancelled());
            assert_eq!(interruption(cancel, &|| past), want, "{at}");
        }
    }

    /// The solve does not depend on the unit of power: the plates emitting 2⁻¹⁰, 1 and 2¹⁰ take
    /// the same shots, settling included (its stop is a share of the emitted power, as the
    /// threshold is), and end with radiosities in that ratio. A power of two scales every product
    /// without rounding, so the ratio is exact.
    #[test]
    fn the_solve_scales_with_the_emitted_power() {
        let settings = SolverSettings { hemicube: 16, ..SolverSettings::default() };
        let solve = |scale: f64| {
            let model = plates(scale);
            let mut solver = Solver::new(&model, settings.clone());
            assert_eq!(solver.run(&CancelToken::new(), &mut Quiet), StopReason::Converged, "scale {scale}");
            let over_shot: f64 = solver.unshot.iter().map(|u| (-u.sum()).max(0.0)).sum();
            assert!(over_shot <= SETTLED * settings.threshold * solver.emitted_scalar, "scale {scale}: {over_shot}");
            (solver.shots, solver.radiosity.clone())
        };
        let (shots, radiosity) = solve(1.0);
        for scale in [1.0 / 1024.0, 1024.0] {
            let (scaled_shots, scaled) = solve(scale);
            assert_eq!(scaled_shots, shots, "scale {scale}");
            for (j, (b, s)) in radiosity.iter().zip(&scaled).enumerate() {
                assert_eq!(b.0 * scale, s.0, "scale {scale}, element {j}");
            }
        }
    }

    /// The emitters' unshot power lands where their shots did. Two plates, a near-black emitter
    /// and a dark grey receiver (ρ = 0.2, so its patches stay weaker than the emitter's): once the
    /// emitter has shot enough of its patches for the shapes to count (β ≥ ½; ω = 1: nothing
    /// over-shot), and before anything reflected shoots, the display adds to each element
    /// `ρ (H + β f Φ_e d_j / (A_j Σ d))`: `H` the even part (all an element gets that nothing has
    /// landed on), `Φ_e` the unshot power of the patches that emit, `f` the landed fraction, `β`
    /// the ambient shape and `d_j` what the shots landed on `j`.
    #[test]
    fn the_emitters_unshot_power_lands_where_their_shots_did() {
        let mut s = Scene::new();
        let light = s.add_material(Material {
            reflectance: Rgb::splat(0.01),
            emission: Radiance(Rgb::ONE),
            ..Material::gltf_default()
        });
        let grey = s.add_material(Material { reflectance: Rgb::splat(0.2), ..Material::gltf_default() });
        quad(&mut s, light, Vec3::ZERO, Vec3::X, Vec3::Y);
        quad(&mut s, grey, Vec3::Z, Vec3::Y, Vec3::X);
        let model = Model::of(&s, &MeshSettings::new(64));
        let mesh = &model.mesh;
        let settings = SolverSettings { hemicube: 16, overshoot: Some(1.0), max_shots: Some(0), ..Default::default() };
        let mut solver = Solver::new(&model, settings);
        while ambient_shape(solver.unshot_fraction()) < 0.5 {
            solver.settings.max_shots = Some(solver.shots + 1);
            assert_eq!(solver.run(&CancelToken::new(), &mut Quiet), StopReason::MaxShots);
        }
        assert!(solver.landed.iter().all(|l| l[1] == [0.0; 3]), "{} shots: one was reflected light", solver.shots);
        let added: Vec<Rgb> = solver
            .display_radiosity()
            .iter()
            .zip(&solver.radiosity)
            .zip(&mesh.elements)
            .map(|((d, b), e)| (d.0 - b.0).zip(e.reflectance, |x, r| x / r))
            .collect();
        let dark = solver.landed.iter().position(|l| l == &[[0.0; 3]; 2]).expect("an element nothing landed on");
        let even = added[dark];
        let mut emitting: Vec<PatchId> =
            mesh.elements.iter().filter(|e| e.emission.0.sum() > 0.0).map(|e| e.patch).collect();
        emitting.sort_unstable_by_key(|p| p.0);
        emitting.dedup();
        let emitters = emitting.iter().fold(Rgb::ZERO, |a, p| a + solver.unshot[p.index()].0);
        let direct = emitters * (ambient_shape(solver.unshot_fraction()) * solver.landed_fraction());
        let to_land = solver.ambient().0 * mesh.element_area();
        // A share of all that is still to land, and not the whole of it.
        assert!(direct.min_channel() > 0.0 && (to_land - direct).min_channel() > 0.0, "{direct:?} of {to_land:?}");
        let landed: Vec<Rgb> = solver.landed.iter().map(|l| Rgb::from_f32(l[0])).collect();
        let total = landed.iter().fold(Rgb::ZERO, |a, &d| a + d);
        let mut lit = 0;
        for (j, e) in mesh.elements.iter().enumerate() {
            let want = (direct * landed[j]).zip(total, |x, t| x / t);
            let got = (added[j] - even) * e.area;
            assert!(off(got, want) <= 1e-9 * direct.max_channel(), "element {j}: {got:?} against {want:?}");
            lit += usize::from(want.sum() > 0.0);
        }
        assert!(lit > 1, "{lit} elements lit");
    }

    /// A power that is not finite anywhere stops the solve as `NotFinite`: it is neither skipped by
    /// the shooter choice nor taken for convergence.
    #[test]
    fn a_non_finite_power_stops_the_solve() {
        for e in [f64::INFINITY, f64::NAN] {
            let model = plates(e);
            let mut solver = Solver::new(&model, SolverSettings { hemicube: 16, ..SolverSettings::default() });
            assert_eq!(solver.run(&CancelToken::new(), &mut Quiet), StopReason::NotFinite, "emission {e}");
        }
        // One patch's power turned NaN mid-solve (as a numerical accident would).
        let model = plates(1.0);
        let mut solver =
            Solver::new(&model, SolverSettings { hemicube: 16, max_shots: Some(3), ..SolverSettings::default() });
        assert_eq!(solver.run(&CancelToken::new(), &mut Quiet), StopReason::MaxShots);
        solver.unshot[1] = Power(Rgb::splat(f64::NAN));
        solver.settings.max_shots = None;
        assert_eq!(solver.run(&CancelToken::new(), &mut Quiet), StopReason::NotFinite);
    }
}
