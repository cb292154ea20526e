//! Job settings: one declaration for every front end.
//!
//! [`Settings`] is the only list of what a job can set. Its clap derive is the CLI's flags
//! (`hemirad render --elements 8000`), its serde derive is the API's query parameters and JSON
//! (`POST /v1/jobs?elements=8000`, the multipart `settings` part), the stored form of a job and the
//! report's `settings`; `api/openapi.yaml`'s schema is checked against it by a test. Every setting
//! has the same name everywhere, and [`Settings::validate`] checks them all against the same
//! [`Caps`] whichever way they came in. Enums are written by their explicit lower-case names.

use crate::bake::Bake;
use crate::formfactor::FormFactors;
use crate::output::{Display, Exposure, ToneMap};
use crate::scene::{Camera, Sky};
use crate::solver::SolverSettings;
use serde::{Deserialize, Serialize};
use std::time::Duration;
use thiserror::Error;

/// Default element budget.
pub const DEFAULT_ELEMENTS: usize = 20_000;
/// Default image width when neither size is given, pixels.
pub const DEFAULT_WIDTH: usize = 512;
/// Most elements one shooting patch may hold.
pub const MAX_PATCH_ELEMENTS: usize = 64;
/// Largest overshooting factor: beyond about 1.8 over-relaxation slows convergence down.
pub const MAX_OVERSHOOT: f64 = 1.9;
/// Largest exposure, stops either way.
pub const MAX_EXPOSURE_STOPS: f64 = 64.0;

/// Everything a job can set (see the module docs). Missing fields take their defaults, unknown
/// ones are refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    /// Image width in pixels (default 512, or from the height and the camera's aspect ratio, up to the image limit).
    #[arg(long)]
    pub width: Option<usize>,
    /// Image height in pixels (default from the width and the camera's aspect ratio, up to the image limit).
    #[arg(long)]
    pub height: Option<usize>,
    /// Element budget for meshing (receivers) [default: 20000, or with a time limit and uniform
    /// meshing, the budget that fits the time].
    #[arg(long)]
    pub elements: Option<usize>,
    /// Elements per shooting patch (1: every element shoots).
    #[arg(long, default_value_t = crate::mesh::DEFAULT_ELEMENTS_PER_PATCH)]
    pub patch_elements: usize,
    /// Hemicube resolution, pixels along the top face (even) [default: 128, with adaptive 256].
    #[arg(long)]
    pub hemicube: Option<usize>,
    /// Stop when unshot power falls below this fraction of the emitted power.
    #[arg(long, default_value_t = crate::solver::DEFAULT_THRESHOLD)]
    pub threshold: f64,
    /// Stop after this many shots.
    #[arg(long)]
    pub max_shots: Option<u64>,
    /// Stop after this many seconds of meshing and solving. With uniform meshing and neither
    /// `elements` nor `hemicube` given, the mesh and the hemicube resolution are chosen to fit it.
    #[arg(long)]
    pub time_limit: Option<f64>,
    /// Render from the N-th camera in scene-graph order (0-based) [default: the first perspective
    /// camera, else one that frames the scene].
    #[arg(long)]
    pub camera: Option<usize>,
    /// Samples per pixel along each axis (box filter over the pixel's footprint).
    #[arg(long, default_value_t = crate::render::DEFAULT_SUPERSAMPLE)]
    pub supersample: usize,
    /// PNG exposure: `auto` (log-average luminance to 0.18) or stops, e.g. `-1.5`.
    #[arg(long, default_value_t = Exposure::Auto, allow_hyphen_values = true)]
    pub exposure: Exposure,
    /// PNG tone curve.
    #[arg(long, value_enum, default_value_t = ToneMap::Aces)]
    pub tonemap: ToneMap,
    /// Baked glTF's vertex colours: `radiance` (unlit white materials) or `irradiance` (radiance over
    /// the reflectance; materials keep their base-colour texture) [default: irradiance for materials
    /// with a base-colour texture, radiance for the rest].
    #[arg(long, value_enum)]
    pub bake: Option<Bake>,
    /// Seed of the per-shot hemicube rotations and eye positions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Shoot every hemicube from the shooter's centroid in a fixed orientation (no randomisation).
    #[arg(long)]
    pub fixed_hemicube: bool,
    /// Overshooting factor in 1..=1.9 (1: off) [default: from the scene's mean reflectance].
    #[arg(long)]
    pub overshoot: Option<f64>,
    /// Start coarser and refine where the picture's error is largest (within the same budget).
    #[arg(long)]
    pub adaptive: bool,
    /// Form factors: `hemicube` only, `hybrid` (exact near field), or `raycast` (exact everywhere).
    #[arg(long, value_enum, default_value_t = FormFactors::Hybrid)]
    pub form_factors: FormFactors,
    /// Shots carrying less than this fraction of the emitted power render the hemicube at half
    /// resolution (0: never).
    #[arg(long, default_value_t = crate::solver::DEFAULT_WEAK_SHOT)]
    pub weak_shot: f64,
    /// Shots carrying more than this fraction of the emitted power render the hemicube at twice
    /// the resolution (0: never).
    #[arg(long, default_value_t = crate::solver::DEFAULT_STRONG_SHOT)]
    pub strong_shot: f64,
    /// Sky radiance in W·m⁻²·sr⁻¹: `L` or `R,G,B` (uniform over the whole sphere), `overcast:L`
    /// (CIE overcast sky of zenith radiance L), `none`, or `auto` (a uniform sky of radiance 1
    /// for a scene that brings no light of its own, else none).
    #[arg(long, default_value_t = SkyChoice::Auto)]
    pub sky: SkyChoice,
    /// Add a diffuse ground of this reflectance under the scene (`--ground` alone: 0.5).
    #[arg(long, num_args = 0..=1, default_missing_value = "0.5")]
    pub ground: Option<f64>,
    /// Meshing rules, by version: 1 cuts the input where surfaces meet; 2 also along the hard
    /// shadows of suns and point lights; 3 also along the outlines of covers (a light panel just
    /// below the ceiling); 4 also along the penumbrae of strong area lights; 5 as 4, with cuts
    /// that survive degenerate input and adaptive meshes without penumbra lines; 6 as 5, with a
    /// search for the element budget's edge length that no longer stops short of it (4 to 6 are
    /// not yet the default) [default: 3]. The settings in force name the
    /// version, so a kept job is rebuilt to the mesh it was solved on by any later server.
    #[arg(long)]
    pub meshing: Option<u32>,
}

/// The latest meshing rules ([`Settings::meshing`]).
pub const MESHING: u32 = 6;

/// The meshing rules a job gets when it names none. Version 5's penumbra lines bring the Cornell
/// box closer to the path tracer (and pass the reference-solver and sliver-twin checks that
/// version 4 failed), but adaptive meshing then falls behind the uniform mesh, where with version
/// 3 it matches it, and the solve takes longer (README, "Accuracy", has the figures); until that
/// is answered it is asked for by name.
pub const DEFAULT_MESHING: u32 = 3;

/// The meshing rules of a kept job whose settings name none: it was meshed before versions were
/// recorded, by version 1.
pub const UNRECORDED_MESHING: u32 = 1;

/// Which sky lights a job (the `sky` setting), written `auto`, `none` or as a [`Sky`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum SkyChoice {
    /// [`DEFAULT_SKY`] for a scene with no emissive surface and no light, else none.
    #[default]
    Auto,
    None,
    Given(Sky),
}

/// The sky a scene that brings no light is lit by under [`SkyChoice::Auto`]: uniform, radiance 1.
pub const DEFAULT_SKY: Sky = Sky::Uniform(crate::color::Radiance(crate::color::Rgb::ONE));

impl std::str::FromStr for SkyChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<SkyChoice, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(SkyChoice::Auto),
            "none" => Ok(SkyChoice::None),
            _ => s.parse::<Sky>().map(SkyChoice::Given).map_err(|e| format!("{e}, `auto` or `none`")),
        }
    }
}

impl std::fmt::Display for SkyChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SkyChoice::Auto => f.write_str("auto"),
            SkyChoice::None => f.write_str("none"),
            SkyChoice::Given(sky) => sky.fmt(f),
        }
    }
}

/// Written as its text (`"auto"`, `"overcast:2"`).
impl Serialize for SkyChoice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// Reads the text, or a bare number for a uniform grey sky (JSON `"sky": 2`).
impl<'de> Deserialize<'de> for SkyChoice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = SkyChoice;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("`auto`, `none`, a radiance `L` or `R,G,B`, or `overcast:L`")
            }
            fn visit_str<E: serde::de::Error>(self, s: &str) -> Result<SkyChoice, E> {
                s.parse().map_err(E::custom)
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<SkyChoice, E> {
                v.to_string().parse().map_err(E::custom)
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<SkyChoice, E> {
                self.visit_f64(v as f64)
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<SkyChoice, E> {
                self.visit_f64(v as f64)
            }
        }
        d.deserialize_any(V)
    }
}

/// The settings with nothing given: the flags' defaults, which are the one place defaults are
/// written.
impl Default for Settings {
    fn default() -> Self {
        #[derive(clap::Parser)]
        struct Defaults {
            #[command(flatten)]
            settings: Settings,
        }
        // The defaults are constants of this file, parsed back by clap; a unit test checks they
        // parse, so this cannot fail at run time.
        <Defaults as clap::Parser>::try_parse_from(["defaults"])
            .map(|d| d.settings)
            .expect("the settings' own defaults parse")
    }
}

/// An image's size from the sides a request gives (`None` when it gives neither), `aspect` =
/// width ÷ height of the picture it follows: a given side is kept as given (the caller checks it
/// against `caps`); a missing one follows the aspect but stops at its cap, so a size the limits
/// allow on the side the caller chose is never refused for the side it did not (that picture is
/// cropped to the cap rather than squeezed: the camera keeps its vertical field of view).
pub fn image_size(width: Option<usize>, height: Option<usize>, aspect: f64, caps: &Caps) -> Option<(usize, usize)> {
    let side = |x: f64, cap: usize| (x.round() as usize).clamp(1, cap.max(1));
    match (width, height) {
        (Some(w), Some(h)) => Some((w, h)),
        (Some(w), None) => Some((w, side(w as f64 / aspect, caps.max_height))),
        (None, Some(h)) => Some((side(h as f64 * aspect, caps.max_width), h)),
        (None, None) => None,
    }
}

/// Upper bounds on settings (the server's are configurable; the CLI uses the defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct Caps {
    pub max_width: usize,
    pub max_height: usize,
    pub max_elements: usize,
    pub max_hemicube: usize,
    pub max_supersample: usize,
}

impl Default for Caps {
    fn default() -> Self {
        Caps { max_width: 16384, max_height: 16384, max_elements: 5_000_000, max_hemicube: 2048, max_supersample: 16 }
    }
}

/// A setting that is out of range, with the reason.
#[derive(Debug, Error, PartialEq)]
#[error("{name}: {reason}")]
pub struct SettingsError {
    pub name: &'static str,
    pub reason: String,
}

fn bad(name: &'static str, reason: String) -> SettingsError {
    SettingsError { name, reason }
}

/// The range a numeric setting must lie in, inclusive unless said otherwise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub name: &'static str,
    pub min: f64,
    pub max: f64,
    /// Whether the ends themselves are excluded.
    pub exclusive: bool,
    /// The step the value must be a whole multiple of, if any.
    pub multiple_of: Option<u64>,
}

impl Settings {
    /// The range of every numeric setting under `caps` (what [`Settings::validate`] checks and
    /// what the API documents).
    pub fn bounds(caps: &Caps) -> Vec<Bounds> {
        let b = |name, min, max| Bounds { name, min, max, exclusive: false, multiple_of: None };
        vec![
            b("width", 1.0, caps.max_width as f64),
            b("height", 1.0, caps.max_height as f64),
            b("elements", 1.0, caps.max_elements as f64),
            b("patch_elements", 1.0, MAX_PATCH_ELEMENTS as f64),
            // Even: a side face is half a face high.
            Bounds { multiple_of: Some(2), ..b("hemicube", 2.0, caps.max_hemicube as f64) },
            Bounds { name: "threshold", min: 0.0, max: 1.0, exclusive: true, multiple_of: None },
            b("max_shots", 0.0, u64::MAX as f64),
            Bounds { name: "time_limit", min: 0.0, max: 1e9, exclusive: true, multiple_of: None },
            b("camera", 0.0, u32::MAX as f64),
            b("supersample", 1.0, caps.max_supersample as f64),
            b("seed", 0.0, u64::MAX as f64),
            b("overshoot", 1.0, MAX_OVERSHOOT),
            b("weak_shot", 0.0, 1.0),
            b("strong_shot", 0.0, 1.0),
            b("ground", 0.0, crate::scene::MAX_REFLECTANCE),
            b("meshing", 1.0, MESHING as f64),
        ]
    }

    /// The numeric settings' values by name (`None` for an unset optional one).
    fn numbers(&self) -> [(&'static str, Option<f64>); 16] {
        [
            ("width", self.width.map(|v| v as f64)),
            ("height", self.height.map(|v| v as f64)),
            ("elements", self.elements.map(|v| v as f64)),
            ("patch_elements", Some(self.patch_elements as f64)),
            ("hemicube", self.hemicube.map(|v| v as f64)),
            ("threshold", Some(self.threshold)),
            ("max_shots", self.max_shots.map(|v| v as f64)),
            ("time_limit", self.time_limit),
            ("camera", self.camera.map(|v| v as f64)),
            ("supersample", Some(self.supersample as f64)),
            ("seed", Some(self.seed as f64)),
            ("overshoot", self.overshoot),
            ("weak_shot", Some(self.weak_shot)),
            ("strong_shot", Some(self.strong_shot)),
            ("ground", self.ground),
            ("meshing", self.meshing.map(f64::from)),
        ]
    }

    /// Checks every setting against `caps`; the error names the first setting at fault.
    pub fn validate(&self, caps: &Caps) -> Result<(), SettingsError> {
        let values = self.numbers();
        for bound in Settings::bounds(caps) {
            let Some(&(_, Some(v))) = values.iter().find(|(n, _)| *n == bound.name) else { continue };
            let inside =
                if bound.exclusive { v > bound.min && v < bound.max } else { v >= bound.min && v <= bound.max };
            if !inside {
                let (open, close) = if bound.exclusive { ("(", ")") } else { ("[", "]") };
                return Err(bad(bound.name, format!("{v} is outside {open}{}, {}{close}", bound.min, bound.max)));
            }
            if let Some(m) = bound.multiple_of {
                if (v / m as f64).fract() != 0.0 {
                    let step = if m == 2 { "even".to_owned() } else { format!("a multiple of {m}") };
                    return Err(bad(bound.name, format!("{v} must be {step}")));
                }
            }
        }
        if let SkyChoice::Given(sky) = self.sky {
            sky.check().map_err(|e| bad("sky", e))?;
        }
        if let Exposure::Ev(ev) = self.exposure {
            if !(ev.is_finite() && ev.abs() <= MAX_EXPOSURE_STOPS) {
                return Err(bad("exposure", format!("{ev} must be `auto` or stops in -64..=64")));
            }
        }
        Ok(())
    }

    /// The element budget in force: the one given (or planned), else [`DEFAULT_ELEMENTS`].
    pub fn element_budget(&self) -> usize {
        self.elements.unwrap_or(DEFAULT_ELEMENTS)
    }

    /// The uniform mesh of the element budget in force, with this job's patch size.
    pub fn uniform_mesh(&self) -> crate::mesh::MeshSettings {
        crate::mesh::MeshSettings {
            elements_per_patch: self.patch_elements,
            shadows: self.meshing.unwrap_or(DEFAULT_MESHING) >= 2,
            covers: self.meshing.unwrap_or(DEFAULT_MESHING) >= 3,
            penumbrae: self.meshing.unwrap_or(DEFAULT_MESHING) >= 4,
            robust_cuts: self.meshing.unwrap_or(DEFAULT_MESHING) >= 5,
            narrowing: if self.meshing.unwrap_or(DEFAULT_MESHING) >= 6 {
                crate::mesh::refine::Narrowing::FinestFit
            } else {
                crate::mesh::refine::Narrowing::MostElements
            },
            ..crate::mesh::MeshSettings::new(self.element_budget())
        }
    }

    /// Whether the mesh and the hemicube resolution are left to the time budget
    /// ([`crate::budget::plan`]): a time limit, uniform meshing, and neither chosen by hand.
    pub fn plans_for_time(&self) -> bool {
        self.time_limit.is_some() && !self.adaptive && self.elements.is_none() && self.hemicube.is_none()
    }

    /// The hemicube resolution in force: the one given, else the default for the meshing mode.
    pub fn hemicube_resolution(&self) -> usize {
        self.hemicube.unwrap_or(if self.adaptive {
            crate::adaptive::ADAPTIVE_HEMICUBE
        } else {
            crate::solver::DEFAULT_HEMICUBE
        })
    }

    pub fn solver(&self) -> SolverSettings {
        SolverSettings {
            hemicube: self.hemicube_resolution(),
            threshold: self.threshold,
            max_shots: self.max_shots,
            time_limit: self.time_limit.map(Duration::from_secs_f64),
            randomize: !self.fixed_hemicube,
            seed: self.seed,
            form_factors: self.form_factors,
            overshoot: self.overshoot,
            weak_shot: self.weak_shot,
            strong_shot: self.strong_shot,
        }
    }

    pub fn display(&self) -> Display {
        Display { exposure: self.exposure, tonemap: self.tonemap }
    }

    /// Image size: explicit sizes win; a missing one follows the camera's aspect (1:1 if none),
    /// by [`image_size`]. With neither given, [`DEFAULT_WIDTH`] wide, shrunk (keeping the aspect)
    /// to fit `caps`.
    pub fn image_size(&self, camera: &Camera, caps: &Caps) -> (usize, usize) {
        let aspect = f64::from(camera.aspect().unwrap_or(1.0)).clamp(1e-3, 1e3);
        let fitted = || {
            let w = (DEFAULT_WIDTH.min(caps.max_width) as f64).min(caps.max_height as f64 * aspect);
            (w.round() as usize).max(1)
        };
        let width = self.width.or_else(|| self.height.is_none().then(fitted));
        image_size(width, self.height, aspect, caps).unwrap_or((1, 1))
    }

    /// `self` with each setting that was not given and whose default lies beyond `caps` at the
    /// cap instead (a server may allow less than the defaults: a job that names no element budget
    /// then gets the most it allows, not a refusal). A time budget's plan chooses within the caps
    /// by itself ([`crate::budget`]).
    pub fn defaults_within(mut self, caps: &Caps) -> Settings {
        if self.plans_for_time() {
            return self;
        }
        if self.elements.is_none() && DEFAULT_ELEMENTS > caps.max_elements {
            self.elements = Some(caps.max_elements);
        }
        if self.hemicube.is_none() && self.hemicube_resolution() > caps.max_hemicube {
            self.hemicube = Some((caps.max_hemicube & !1).max(2));
        }
        self
    }

    /// Settings from `name=value` pairs (query parameters, or a JSON object flattened to them),
    /// the later of two equal names winning; what is not given takes its default.
    pub fn from_pairs<'a>(pairs: impl IntoIterator<Item = (&'a str, String)>) -> Result<Settings, String> {
        let mut merged: Vec<(&str, String)> = Vec::new();
        for (k, v) in pairs {
            match merged.iter_mut().find(|(n, _)| *n == k) {
                Some(slot) => slot.1 = v,
                None => merged.push((k, v)),
            }
        }
        let query = serde_urlencoded::to_string(&merged).map_err(|e| e.to_string())?;
        serde_urlencoded::from_str(&query).map_err(|e| e.to_string())
    }

    /// The `name=value` pairs of a JSON object of settings (the multipart `settings` part): numbers,
    /// booleans and strings as their text. `null` is refused, as the API's `SettingsInput` says: a
    /// setting left to its default is left out.
    pub fn json_pairs(object: &serde_json::Map<String, serde_json::Value>) -> Result<Vec<(&str, String)>, String> {
        let mut out = Vec::new();
        for (k, v) in object {
            let text = match v {
                serde_json::Value::Null => {
                    return Err(format!("{k}: null is not a value (leave the field out for its default)"))
                }
                serde_json::Value::Bool(b) => b.to_string(),
                serde_json::Value::Number(n) => n.to_string(),
                serde_json::Value::String(s) => s.clone(),
                _ => return Err(format!("{k}: expected a number, a string or a boolean")),
            };
            out.push((k.as_str(), text));
        }
        Ok(out)
    }
}

/// What kind of value a setting takes, as its flag's parser reads it.
#[derive(Clone, Debug, PartialEq)]
pub enum Kind {
    /// Given or not (`--adaptive`; `adaptive=true` in the API).
    Flag,
    Integer,
    Number,
    /// One of these names.
    Choice(Vec<String>),
    /// Text the setting's own parser reads (`exposure`: `auto` or stops).
    Text,
}

/// One setting as a front end presents it. Everything here is read off the declaration — the
/// flag's help and parser, the default, [`Settings::bounds`] — so a form or schema built from it
/// never repeats a name, a default or a limit.
#[derive(Clone, Debug, PartialEq)]
pub struct Described {
    pub name: String,
    /// The flag's help, which is the field's doc comment.
    pub help: String,
    pub kind: Kind,
    /// The default as the API writes it; `null` where it follows from other settings or the scene.
    pub default: serde_json::Value,
    /// The range under the caps in force, for numeric settings.
    pub bounds: Option<Bounds>,
}

impl Settings {
    /// Every setting in declaration order, described under `caps`.
    pub fn describe(caps: &Caps) -> Vec<Described> {
        use clap::Args;
        use std::any::TypeId;
        let defaults = match serde_json::to_value(Settings::default()) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => serde_json::Map::new(),
        };
        let bounds = Settings::bounds(caps);
        let integers = [TypeId::of::<usize>(), TypeId::of::<u64>(), TypeId::of::<u32>()];
        let cmd = Settings::augment_args(clap::Command::new("settings"));
        cmd.get_arguments()
            .filter_map(|arg| {
                let name = arg.get_id().as_str();
                let default = defaults.get(name)?.clone();
                let parser = arg.get_value_parser().type_id();
                let choices: Vec<String> = arg.get_possible_values().iter().map(|p| p.get_name().to_owned()).collect();
                // A flag's parser is a bool's, which has the possible values true and false.
                let kind = if matches!(arg.get_action(), clap::ArgAction::SetTrue) {
                    Kind::Flag
                } else if !choices.is_empty() {
                    Kind::Choice(choices)
                } else if integers.iter().any(|t| parser == *t) {
                    Kind::Integer
                } else if parser == TypeId::of::<f64>() {
                    Kind::Number
                } else {
                    Kind::Text
                };
                let help = arg.get_long_help().or(arg.get_help()).map(|h| h.to_string()).unwrap_or_default();
                let bounds = bounds.iter().find(|b| b.name == name).copied();
                Some(Described { name: name.to_owned(), help, kind, default, bounds })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_parse_and_validate() {
        let s = Settings::default();
        assert_eq!(s.element_budget(), DEFAULT_ELEMENTS);
        assert_eq!(s.form_factors, FormFactors::Hybrid);
        assert_eq!(s.hemicube_resolution(), crate::solver::DEFAULT_HEMICUBE);
        s.validate(&Caps::default()).unwrap();
        // The serde defaults are the clap defaults.
        let from_json: Settings = serde_json::from_str("{}").unwrap();
        assert_eq!(from_json, s);
    }

    #[test]
    fn every_field_round_trips_through_json_and_pairs_by_one_name() {
        let s = Settings {
            width: Some(320),
            height: Some(200),
            elements: Some(1234),
            patch_elements: 4,
            hemicube: Some(64),
            threshold: 0.02,
            max_shots: Some(99),
            time_limit: Some(12.5),
            camera: Some(1),
            supersample: 2,
            exposure: Exposure::Ev(-1.5),
            tonemap: ToneMap::Reinhard,
            bake: Some(Bake::Irradiance),
            seed: 7,
            fixed_hemicube: true,
            overshoot: Some(1.25),
            adaptive: true,
            form_factors: FormFactors::Raycast,
            weak_shot: 0.002,
            strong_shot: 0.01,
            sky: SkyChoice::Given(Sky::Overcast(crate::color::Radiance(crate::color::Rgb::new(0.5, 1.0, 2.0)))),
            ground: Some(0.3),
            meshing: Some(1),
        };
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["form_factors"], "raycast");
        assert_eq!(json["tonemap"], "reinhard");
        assert_eq!(serde_json::from_value::<Settings>(json.clone()).unwrap(), s);
        let pairs = Settings::json_pairs(json.as_object().unwrap()).unwrap();
        assert_eq!(Settings::from_pairs(pairs).unwrap(), s);
        // The CLI spells each the same way, with dashes.
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            s: Settings,
        }
        let mut args = vec!["x".to_owned()];
        for (k, v) in json.as_object().unwrap() {
            let flag = format!("--{}", k.replace('_', "-"));
            match v {
                serde_json::Value::Bool(true) => args.push(flag),
                serde_json::Value::Bool(false) | serde_json::Value::Null => {}
                serde_json::Value::String(t) => args.extend([flag, t.clone()]),
                other => args.extend([flag, other.to_string()]),
            }
        }
        assert_eq!(<Cli as clap::Parser>::try_parse_from(&args).unwrap().s, s);
    }

    /// Each meshing version adds one rule to the one before, and a job that names none gets
    /// [`DEFAULT_MESHING`]'s: a version's mesh must not change under a kept job.
    #[test]
    fn each_meshing_version_adds_its_rule() {
        use crate::mesh::refine::Narrowing;
        let rules = |meshing| {
            let m = Settings { meshing, ..Settings::default() }.uniform_mesh();
            [m.shadows, m.covers, m.penumbrae, m.robust_cuts, m.narrowing == Narrowing::FinestFit]
        };
        for v in 1..=MESHING {
            let on = rules(Some(v));
            let expected: Vec<bool> = (2..=MESHING).map(|rule| v >= rule).collect();
            assert_eq!(on.to_vec(), expected, "version {v}");
        }
        assert_eq!(rules(None), rules(Some(DEFAULT_MESHING)));
    }

    #[test]
    fn a_number_just_inside_a_bound_stays_inside_it() {
        // The largest double below the time limit's exclusive bound of 1e9, as JSON writes it.
        let part = serde_json::from_str::<serde_json::Value>(r#"{"time_limit": 999999999.9999999}"#).unwrap();
        let pairs = Settings::json_pairs(part.as_object().unwrap()).unwrap();
        let s = Settings::from_pairs(pairs).unwrap();
        assert!(s.time_limit.unwrap() < 1e9);
        s.validate(&Caps::default()).unwrap();
    }

    #[test]
    fn later_pairs_win_and_unknown_or_bad_ones_are_named() {
        let s = Settings::from_pairs([("elements", "10".to_owned()), ("elements", "20".to_owned())]).unwrap();
        assert_eq!(s.elements, Some(20));
        assert!(Settings::from_pairs([("colour", "red".to_owned())]).unwrap_err().contains("colour"));
        assert!(Settings::from_pairs([("elements", "many".to_owned())]).is_err());
        let e = Settings { hemicube: Some(33), ..Settings::default() }.validate(&Caps::default()).unwrap_err();
        assert_eq!(e.name, "hemicube");
        let e = Settings { weak_shot: 2.0, ..Settings::default() }.validate(&Caps::default()).unwrap_err();
        assert_eq!(e.name, "weak_shot");
        let e = Settings { threshold: 1.0, ..Settings::default() }.validate(&Caps::default()).unwrap_err();
        assert_eq!(e.name, "threshold");
        let e = Settings { ground: Some(1.0), ..Settings::default() }.validate(&Caps::default()).unwrap_err();
        assert_eq!(e.name, "ground");
        assert!(Settings::from_pairs([("sky", "bright".to_owned())]).unwrap_err().contains("sky"));
    }

    #[test]
    fn sky_and_ground_read_every_way_they_are_written() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            s: Settings,
        }
        let cli = |args: &[&str]| <Cli as clap::Parser>::try_parse_from(args).map(|c| c.s);
        let s = cli(&["x", "--ground"]).unwrap();
        assert_eq!(s.ground, Some(crate::scene::ground::DEFAULT_GROUND), "--ground alone");
        assert_eq!((s.sky, Settings::default().ground), (SkyChoice::Auto, None));
        assert_eq!(cli(&["x", "--ground", "0.25"]).unwrap().ground, Some(0.25));
        let s = cli(&["x", "--sky", "none"]).unwrap();
        assert_eq!(s.sky, SkyChoice::None);
        let s = cli(&["x", "--sky", "overcast:2"]).unwrap();
        assert_eq!(s.sky, SkyChoice::Given(Sky::Overcast(crate::color::Radiance(crate::color::Rgb::splat(2.0)))));
        assert!(cli(&["x", "--sky", "-1"]).is_err());
        // JSON takes a bare number for a uniform grey sky.
        let s: Settings = serde_json::from_str(r#"{"sky": 1.5, "ground": 0.2}"#).unwrap();
        assert_eq!(
            (s.sky, s.ground),
            (SkyChoice::Given(Sky::Uniform(crate::color::Radiance(crate::color::Rgb::splat(1.5)))), Some(0.2))
        );
        assert_eq!(serde_json::to_value(s).unwrap()["sky"], "1.5");
    }

    #[test]
    fn the_description_covers_every_setting_with_its_kind_default_and_bounds() {
        let caps = Caps { max_elements: 777, ..Caps::default() };
        let described = Settings::describe(&caps);
        let names: Vec<&str> = described.iter().map(|d| d.name.as_str()).collect();
        let json = serde_json::to_value(Settings::default()).unwrap();
        let mut declared: Vec<&str> = json.as_object().unwrap().keys().map(String::as_str).collect();
        let mut sorted = names.clone();
        sorted.sort();
        declared.sort();
        assert_eq!(sorted, declared);
        assert_eq!(names[..2], ["width", "height"], "declaration order");
        let get = |n: &str| described.iter().find(|d| d.name == n).unwrap();
        assert_eq!(get("elements").kind, Kind::Integer);
        assert_eq!(get("elements").default, serde_json::Value::Null, "20000, or planned for the time limit");
        assert_eq!(get("elements").bounds.map(|b| b.max), Some(777.0));
        assert_eq!(get("width").kind, Kind::Integer);
        assert_eq!(get("width").default, serde_json::Value::Null);
        assert_eq!(get("threshold").kind, Kind::Number);
        assert!(get("threshold").bounds.is_some_and(|b| b.exclusive));
        assert_eq!(get("max_shots").kind, Kind::Integer);
        assert_eq!(get("overshoot").kind, Kind::Number);
        assert_eq!(get("adaptive").kind, Kind::Flag);
        assert_eq!(get("adaptive").default, false);
        assert_eq!(get("tonemap").kind, Kind::Choice(vec!["aces".into(), "reinhard".into(), "clamp".into()]));
        assert_eq!(get("exposure").kind, Kind::Text);
        assert_eq!(get("exposure").default, "auto");
        assert!(get("supersample").help.starts_with("Samples per pixel"));
        assert!(described.iter().all(|d| !d.help.is_empty()), "every setting has help");
    }

    #[test]
    fn a_stored_settings_object_of_the_first_format_still_reads() {
        // What `--data-dir` format 1 wrote: a subset of the fields, automatic exposure as null.
        let v1 = r#"{"width":null,"height":64,"elements":500,"patch_elements":16,"hemicube":32,
            "threshold":0.01,"max_shots":null,"time_limit":600.0,"camera":null,"supersample":4,
            "exposure":null,"tonemap":"clamp"}"#;
        let s: Settings = serde_json::from_str(v1).unwrap();
        assert_eq!((s.height, s.hemicube, s.exposure, s.tonemap), (Some(64), Some(32), Exposure::Auto, ToneMap::Clamp));
    }
}
