//! Time budgets: the mesh and the hemicube resolution chosen for a job's time limit.
//!
//! A job that gives a time limit T and leaves the element budget and the hemicube resolution to
//! hemirad ([`Settings::plans_for_time`]) is meshed for T rather than meshed for an unlimited run
//! and cut short: a solve stopped a third of the way shows the ambient estimate of most of its
//! light, where a coarser mesh solved to the end shows the light itself.
//!
//! [`plan`] first solves the scene itself on a small pilot mesh, to measure what the cost depends
//! on and no formula knows — how many shots the scene's inter-reflection takes per element, and
//! what a shot costs on this machine — and then picks the largest element budget N whose
//! predicted meshing and solving fit what is left of T:
//!
//! ```text
//! t(N) = m·N + k·N · τ · (1 + R(N)²/R_K²) / (1 + R₀²/R_K²)
//! ```
//!
//! with m the pilot's meshing seconds per element, k its shots per element (shots go with the
//! patches, which a uniform mesh makes in proportion to its elements), τ its seconds per shot at
//! its resolution R₀, and [`KNEE`] (R_K) the resolution at which a shot's pixel work equals the
//! rest of it (its row, the near field, the bookkeeping). The resolution follows the mesh,
//! `R(N) ≈ 0.75 √N` ([`hemicube_for`]), the pairing on the frontier of error against time for
//! the Cornell box (README, "Time budgets"). The solve that follows still stops at the deadline
//! if the prediction was short, so a wrong guess costs accuracy, never the time limit.

use crate::cancel::{CancelToken, Interrupted};
use crate::model::Model;
use crate::scene::Scene;
use crate::settings::{Caps, Settings};
use crate::solver::{Quiet, Solver, StopReason};
use serde::Serialize;
use std::time::{Duration, Instant};

/// Element budget of the pilot mesh: enough patches for the scene's inter-reflection to show in
/// the shot count, few enough that the pilot costs a small part of a short budget.
pub const PILOT_ELEMENTS: usize = 500;
/// Most of the time limit the pilot may take (it takes far less where the budget fits the scene).
/// A pilot cut short extrapolates its shot count; one that could not finish a shot plans the
/// coarsest mesh.
pub const PILOT_SHARE: f64 = 0.25;
/// Longest pilot solve, seconds, whatever the limit: the server plans while the submission waits
/// for its answer.
pub const MAX_PILOT_SECONDS: f64 = 2.0;
/// Hemicube resolution at which a shot's pixel work equals the rest of its cost (fitted to the
/// Cornell box's shot times at R = 32…128 on two cores).
pub const KNEE: f64 = 110.0;
/// The planned resolution over √N: R² ≈ 0.56 N, about half a top-face pixel per element. On the
/// Cornell box's grid of meshes and resolutions (README, "Time budgets") this pairing is on the
/// frontier of error against time from 0.3 s to 4 s; R = √N costs more for the same error in
/// the middle of that range.
pub const PIXELS_PER_ROOT: f64 = 0.75;
/// Range of the planned hemicube resolution.
pub const MIN_HEMICUBE: usize = 16;
pub const MAX_HEMICUBE: usize = 256;

/// What the pilot solve measured.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Pilot {
    pub elements: usize,
    pub hemicube: usize,
    pub shots: u64,
    /// Whether it converged; if not, [`Pilot::shots_to_converge`] is extrapolated from its unshot
    /// power's decay.
    pub converged: bool,
    pub shots_to_converge: f64,
    pub mesh_seconds: f64,
    pub solve_seconds: f64,
}

/// The choices a time budget made, and why (the report's `budget`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Plan {
    /// The job's time limit, seconds (meshing and solving).
    pub time_limit: f64,
    /// The element budget chosen.
    pub elements: usize,
    /// The hemicube resolution chosen.
    pub hemicube: usize,
    /// Predicted meshing and solving of the chosen mesh, seconds.
    pub predicted_seconds: f64,
    pub pilot: Pilot,
}

/// The hemicube resolution planned for `elements`: the even number nearest [`PIXELS_PER_ROOT`] × √N,
/// within [`MIN_HEMICUBE`]..=[`MAX_HEMICUBE`] and the cap.
pub fn hemicube_for(elements: usize, max_hemicube: usize) -> usize {
    let r = (PIXELS_PER_ROOT * (elements as f64).sqrt() / 2.0).round() as usize * 2;
    r.clamp(MIN_HEMICUBE, MAX_HEMICUBE).min(max_hemicube & !1).max(2)
}

impl Pilot {
    /// Predicted meshing and solving seconds of an element budget of `n` at resolution `r`.
    pub fn predict(&self, n: usize, r: usize) -> f64 {
        if self.shots == 0 {
            // Not one shot within the pilot's time: nothing to scale, and nothing larger fits.
            return if n <= self.elements { self.mesh_seconds } else { f64::INFINITY };
        }
        let scale = n as f64 / self.elements.max(1) as f64;
        let per_shot = self.solve_seconds / self.shots.max(1) as f64;
        let pixels = |r: f64| 1.0 + (r / KNEE).powi(2);
        self.mesh_seconds * scale
            + self.shots_to_converge * scale * per_shot * pixels(r as f64) / pixels(self.hemicube as f64)
    }

    /// The largest element budget whose prediction fits `seconds`, with its resolution and
    /// prediction; the smallest budget (1: the scene's own faces) when none fits.
    pub fn choose(&self, seconds: f64, caps: &Caps) -> (usize, usize, f64) {
        let at = |n: usize| {
            let r = hemicube_for(n, caps.max_hemicube);
            (n, r, self.predict(n, r))
        };
        let (mut lo, mut hi) = (1usize, caps.max_elements.max(1));
        if at(hi).2 <= seconds {
            return at(hi);
        }
        if at(lo).2 > seconds {
            return at(lo);
        }
        // The prediction rises with n: bisect for the last n that fits.
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if at(mid).2 <= seconds {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        at(lo)
    }
}

/// Shots a solve needs to converge, from one that stopped after `shots` with `unshot` of the
/// emitted power left, taking the unshot power to fall geometrically (as progressive refinement's
/// does once past its first shots) down to `threshold`.
fn extrapolate(shots: u64, unshot: f64, threshold: f64) -> f64 {
    let shots = shots as f64;
    if unshot <= threshold || unshot.is_nan() {
        return shots;
    }
    if unshot >= 1.0 {
        // Nothing to fit a decay to: as if the light had barely begun to go out.
        return shots / PILOT_SHARE;
    }
    shots * threshold.ln() / unshot.ln()
}

/// Plans `settings` (which [`Settings::plans_for_time`]) for `scene`: runs the pilot and picks the
/// mesh and the resolution (see the module docs). `light` gives the pilot's model the lights the
/// job's model will have beyond the scene's own (the sky); `cancel` stops the pilot.
///
/// When the plan is no larger than the pilot, the pilot's model comes back too (with the scene's
/// own lights only), meshed to the plan's budget: a scene too large for its time limit is not
/// meshed twice.
pub fn plan(
    scene: &Scene,
    settings: &Settings,
    caps: &Caps,
    light: &dyn Fn(&mut Model),
    cancel: &CancelToken,
) -> Result<(Plan, Option<Model>), Interrupted> {
    let time_limit = settings.time_limit.unwrap_or(f64::INFINITY);
    let started = Instant::now();
    let interrupted = || cancel.is_cancelled();
    // Meshed as the job would be at the pilot's budget, so that a plan kept at that budget can
    // keep this model.
    let pilot_budget = PILOT_ELEMENTS.min(caps.max_elements);
    let mesh = Settings { elements: Some(pilot_budget), ..settings.clone() }.uniform_mesh();
    let mut model = Model::build(scene, &mesh, &interrupted)?;
    light(&mut model);
    let mesh_seconds = started.elapsed().as_secs_f64();
    let elements = model.mesh.elements.len();
    let hemicube = hemicube_for(elements, caps.max_hemicube);
    let mut solver_settings = Settings { hemicube: Some(hemicube), ..settings.clone() }.solver();
    let pilot_limit = (time_limit * PILOT_SHARE - mesh_seconds).clamp(0.0, MAX_PILOT_SECONDS);
    solver_settings.time_limit = Some(Duration::from_secs_f64(pilot_limit));
    let threshold = solver_settings.threshold;
    let solve_started = Instant::now();
    let mut solver = Solver::new(&model, solver_settings);
    let stop = solver.run(cancel, &mut Quiet);
    if stop == StopReason::Cancelled {
        return Err(Interrupted);
    }
    let progress = solver.progress();
    let pilot = Pilot {
        elements,
        hemicube,
        shots: progress.shots,
        converged: stop == StopReason::Converged,
        shots_to_converge: extrapolate(progress.shots, progress.unshot_fraction.abs(), threshold),
        mesh_seconds,
        solve_seconds: solve_started.elapsed().as_secs_f64(),
    };
    drop(solver);
    let left = (time_limit - started.elapsed().as_secs_f64()).max(0.0);
    // The plan fills all that is left: the prediction runs high (the pilot's shots each carry more
    // of the light, so more of them render at double resolution), and that is the margin (README,
    // "Time budgets", has the measured ratio); a plan that overruns ends on the ambient estimate
    // of its last few shots' light.
    let (elements, hemicube, predicted_seconds) = pilot.choose(left, caps);
    if elements <= pilot.elements {
        model.lights = scene.lights.clone();
        let predicted_seconds = pilot.predict(pilot.elements, pilot.hemicube);
        let plan = Plan { time_limit, elements: pilot_budget, hemicube: pilot.hemicube, predicted_seconds, pilot };
        return Ok((plan, Some(model)));
    }
    Ok((Plan { time_limit, elements, hemicube, predicted_seconds, pilot }, None))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pilot() -> Pilot {
        Pilot {
            elements: 500,
            hemicube: 22,
            shots: 125,
            converged: true,
            shots_to_converge: 125.0,
            mesh_seconds: 0.002,
            solve_seconds: 0.025,
        }
    }

    #[test]
    fn the_resolution_follows_the_square_root_of_the_mesh_within_its_range_and_the_cap() {
        assert_eq!(hemicube_for(3600, 2048), 46);
        assert_eq!(hemicube_for(16_900, 2048), 98);
        assert_eq!(hemicube_for(10, 2048), MIN_HEMICUBE);
        assert_eq!(hemicube_for(10_000_000, 2048), MAX_HEMICUBE);
        assert_eq!(hemicube_for(16_900, 81), 80, "even, under the cap");
        assert!((1..200_000).step_by(997).all(|n| hemicube_for(n, 2048).is_multiple_of(2)));
    }

    #[test]
    fn the_pilot_predicts_itself_and_the_plan_fills_the_time_it_is_given() {
        let p = pilot();
        // At its own size and resolution the model gives back what the pilot took.
        assert!((p.predict(500, 22) - 0.027).abs() < 1e-12);
        // Shots go with the elements, and a shot's cost with its pixels past the knee.
        let big = p.predict(50_000, 22);
        assert!((big - 2.7).abs() < 1e-9, "{big}");
        assert!(p.predict(50_000, 220) > 3.9 * big, "R = 2 × KNEE costs (1 + 4)/(1 + 0.04) as much");
        let caps = Caps::default();
        let mut last = 0;
        for seconds in [0.05, 0.3, 1.0, 3.0, 10.0] {
            let (n, r, t) = p.choose(seconds, &caps);
            assert!(t <= seconds, "{n} elements predicted {t} s for {seconds} s");
            let (_, _, over) = p.choose(f64::INFINITY, &Caps { max_elements: n + 1, ..caps.clone() });
            assert!(over > seconds, "{n} is the largest budget that fits {seconds} s");
            assert_eq!(r, hemicube_for(n, caps.max_hemicube));
            assert!(n > last, "more time, more elements");
            last = n;
        }
        // No time at all: the coarsest mesh; unlimited time: the cap.
        assert_eq!(p.choose(0.0, &caps).0, 1);
        assert_eq!(p.choose(f64::INFINITY, &Caps { max_elements: 7000, ..caps }).0, 7000);
    }

    #[test]
    fn a_pilot_cut_short_extrapolates_its_geometric_decay() {
        // Unshot 10 % after 100 shots: 1 % is twice as many shots away on a geometric decay.
        assert!((extrapolate(100, 0.1, 0.01) - 200.0).abs() < 1e-9);
        assert_eq!(extrapolate(100, 0.005, 0.01), 100.0, "converged");
        assert_eq!(extrapolate(1, 1.0, 0.01), 1.0 / PILOT_SHARE, "no decay to fit");
        // A pilot that did not finish one shot plans nothing larger than itself.
        let none = Pilot { shots: 0, converged: false, shots_to_converge: 0.0, ..pilot() };
        assert_eq!(none.choose(10.0, &Caps::default()).0, 500);
        assert!(none.predict(501, 22).is_infinite());
    }
}
